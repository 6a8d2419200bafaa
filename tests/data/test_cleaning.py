"""Every cleaning rule: a case it catches and one it lets through, at the function level and
end to end through a conversion whose fixture has the fault planted."""

import numpy as np
import pytest

from abot.data import cleaning as cl
from abot.data.cleaning import CleaningConfig, check_instruction
from abot.data.convert import convert
from abot.data.fixtures import texture, write_libero
from abot.data.source import Source

CFG = CleaningConfig()
rng = np.random.default_rng(3)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", cl.EMPTY_INSTRUCTION),
        ("   ", cl.EMPTY_INSTRUCTION),
        ("None", cl.EMPTY_INSTRUCTION),
        ("default task", cl.EMPTY_INSTRUCTION),
        ("1234 ...", cl.GARBLED_INSTRUCTION),
        ("pick up the cup\\n", cl.GARBLED_INSTRUCTION),
        ("open the \x1b[31mdrawer", cl.GARBLED_INSTRUCTION),
        ("put the bowl\x00 on the plate", cl.GARBLED_INSTRUCTION),
        ("pick up the caf\u00c3\u00a9 cup", cl.GARBLED_INSTRUCTION),
        ("stack the blocks!!!!!!", cl.GARBLED_INSTRUCTION),
        ("xkcdqwrtzp the cup", cl.GARBLED_INSTRUCTION),
        ("öffne die Schublade", cl.NON_ENGLISH),
        ("ouvrir le tiroir", cl.NON_ENGLISH),
        ("打开抽屉", cl.NON_ENGLISH),
        ("apri il cassetto", cl.NON_ENGLISH),
    ],
)
def test_bad_instructions_are_dropped_with_their_reason(text, reason):
    v = check_instruction(text, CFG)
    assert v.text is None and v.dropped == (reason,)


@pytest.mark.parametrize(
    "text",
    [
        "open the drawer",
        "push the puck to the red goal",
        "peg insert side",
        "stack blocks",
        "press button",
        "insert the peg into the socket",
        "turn on the stove and put the moka pot on it",
    ],
)
def test_good_instructions_pass_unchanged(text):
    assert check_instruction(text, CFG) == cl.InstructionVerdict(text)


def test_instructions_are_refined_and_translated_by_the_hook():
    v = check_instruction("  Open   the drawer. ", CFG)
    assert v.text == "open the drawer" and v.refined == (cl.INSTRUCTION_NORMALISED,)
    assert check_instruction("ABB arm: open", CFG).text == "ABB arm: open"  # acronyms keep case
    hook = {"öffne die Schublade": "open the drawer"}.get
    v = check_instruction("öffne die Schublade", CFG, translate=hook)
    assert v.text == "open the drawer" and cl.TRANSLATED in v.refined
    bad_hook = {"öffne die Schublade": "ouvrir le tiroir"}.get
    assert check_instruction("öffne die Schublade", CFG, translate=bad_hook).dropped == (
        cl.NON_ENGLISH,
    )


def box_blur(img, k=7):
    out = np.zeros(img.shape, dtype=np.float64)
    pad = np.pad(img.astype(np.float64), ((k // 2, k // 2), (k // 2, k // 2), (0, 0)), mode="edge")
    for dy in range(k):
        for dx in range(k):
            out += pad[dy : dy + img.shape[0], dx : dx + img.shape[1]]
    return (out / k**2).astype(np.uint8)


def test_blank_and_blurred_frames():
    sharp = [texture(rng, 64) for _ in range(8)]
    assert cl.check_frames(sharp, CFG) is None
    black = [np.zeros((64, 64, 3), np.uint8)] * 2 + sharp[:6]
    assert cl.check_frames(black, CFG)[0] == cl.BLANK_FRAMES
    one_black = [np.zeros((64, 64, 3), np.uint8)] + [texture(rng, 64) for _ in range(10)]
    assert cl.check_frames(one_black, CFG) is None  # 1 of 11 is under the 10 % bar
    grey = [
        np.full((64, 64, 3), 128, np.uint8) + rng.integers(0, 3, (64, 64, 3), dtype=np.uint8)
    ] * 8
    assert cl.check_frames(grey, CFG)[0] == cl.BLANK_FRAMES  # near-constant
    blurred = [box_blur(f, 15) for f in sharp]
    assert min(cl.sharpness(f) for f in sharp) > 1000 and max(cl.sharpness(f) for f in blurred) < 10
    assert cl.check_frames(blurred, CFG)[0] == cl.MOTION_BLUR
    assert cl.check_frames(blurred[:3] + sharp[:5], CFG) is None


def outliers(lengths, tasks=None):
    return cl.length_outliers(np.array(lengths), CFG, tasks)[0].tolist()


def test_abnormal_lengths():
    assert outliers([100, 104, 98, 101, 99, 103, 400, 3]) == [False] * 6 + [True, True]
    assert not any(outliers([50] * 9))
    # Fixed-length data: a frame or two off is normal, a third longer is not.
    assert not any(outliers([400] * 95 + [399] * 5))
    assert not any(outliers([50] * 9 + [51]))
    assert outliers([50] * 9 + [70]) == [False] * 9 + [True]
    # Too few episodes for a robust z-score: only too-short counts.
    assert outliers([100, 400, 10]) == [False, False, False]


def test_abnormal_lengths_are_judged_within_each_task():
    short, long = [30, 31, 29, 30, 32, 30, 31, 30], [120, 118, 122, 121, 119]
    lengths = short + long + [400]
    tasks = ["open the drawer"] * 8 + ["stack the blocks"] * 6
    # Against the whole dataset the long task's ordinary episodes look abnormal too.
    assert outliers(lengths) == [False] * 8 + [True] * 6
    assert outliers(lengths, tasks) == [False] * 13 + [True]
    _, median, own = cl.length_outliers(np.array(lengths), CFG, tasks)
    assert median.tolist() == [30.0] * 8 + [120.5] * 6 and own.all()
    # A task with fewer episodes than a robust z-score needs is judged against all of them.
    lengths, tasks = [*short, 31, 400], [*tasks[:8], "wipe", "wipe"]
    flagged, median, own = cl.length_outliers(np.array(lengths), CFG, tasks)
    assert flagged.tolist() == [False] * 9 + [True]
    assert median[8:].tolist() == [np.median(lengths)] * 2
    assert own.tolist() == [True] * 8 + [False] * 2
    # A scripted expert repeats itself to a frame, so its MAD is tiny: a retry 18 % longer
    # than the median stays (the floor of the scale), one 54 % longer does not.
    tight = [84, 85, 89, 90, 90, 90, 91, 93, 95]
    assert outliers([*tight, 106]) == [False] * 10
    assert outliers([*tight, 139]) == [False] * 9 + [True]
    with pytest.raises(ValueError, match="tasks: 2 keys for 10 episodes"):
        cl.length_outliers(np.array(lengths), CFG, tasks[:2])


@pytest.mark.slow
def test_a_long_task_keeps_its_episodes_end_to_end(tmp_path):
    tasks = ("put the bowl on the plate", "open the top drawer", "stack the red block on the cup")
    # Task 2 (episodes 2, 5, 8, 11, 14) takes four times as long; episode 11 is its outlier.
    root = write_libero(
        tmp_path / "mixed",
        episodes=15,
        tasks=tasks,
        size=16,
        length=lambda e: 200 if e == 11 else (60 + e % 4 if e % 3 == 2 else 15 + e % 3),
    )
    report = convert([Source.from_preset("libero", root)], tmp_path / "out", workers=1)
    d = report.to_dict()["datasets"]["mixed"]
    assert d["dropped_by"] == {cl.ABNORMAL_LENGTH: 1} and d["kept"] == 14
    (ep,) = [e for e in report.episodes if not e["kept"]]
    assert ep["episode_index"] == 11
    assert ep["details"] == [f"{cl.ABNORMAL_LENGTH}: 200 frames, its task's median 62"]


def test_jumps_in_unified_actions_and_states():
    mask = np.array([False] * 7 + [True] * 7)
    u = np.zeros((20, 14))
    u[:, 7:10] = 0.01
    state = np.zeros((20, 14))
    state[:, 7] = np.arange(20) * 0.01
    assert cl.jump(u, state, mask, CFG) is None
    u2 = u.copy()
    u2[5, 8] = 0.5
    assert "right action translation 0.5" in cl.jump(u2, state, mask, CFG)
    u3 = u.copy()
    u3[7, 10:13] = [0, 0, 2.0]
    assert "action rotation 2 rad at step 7" in cl.jump(u3, state, mask, CFG)
    s2 = state.copy()
    s2[12:, 9] += 0.7  # the pose teleports between frames 11 and 12
    assert "state translation 0.7 m at step 11" in cl.jump(u, s2, mask, CFG)


def test_timestamp_and_video_rate_mismatch():
    t = np.arange(30) / 20
    assert cl.timestamp_problem(t, 20, 30, {"cam": 1.5}, CFG) is None
    gap = np.delete(t, 10)
    assert "step 9 lasts 0.1 s" in cl.timestamp_problem(gap, 20, 29, {}, CFG)
    assert "video cam lasts 1.000 s" in cl.timestamp_problem(t, 20, 30, {"cam": 1.0}, CFG)


def test_config_is_validated():
    with pytest.raises(ValueError, match="CleaningConfig.max_step_m must be finite and >= 0"):
        CleaningConfig(max_step_m=-1.0)


def planted(ep, t, frame):
    """Episode 1: black main camera; 2: a teleport; 3: non-English; 4: a placeholder task;
    6: a timestamp gap (frames dropped by the recorder); 7 is ~7x longer than the others;
    8: a motion-blurred wrist camera; 9: NaN in one state row."""
    if ep == 1:
        frame["observation.images.image"] = np.zeros_like(frame["observation.images.image"])
    if ep == 2 and t >= 15:
        frame["observation.state"] = frame["observation.state"] + np.float32(
            [0.6, 0, 0, 0, 0, 0, 0, 0]
        )
    if ep == 3:
        frame["task"] = "öffne die Schublade"
    if ep == 4:
        frame["task"] = "n/a"
    if ep == 8:
        frame["observation.images.wrist_image"] = box_blur(
            frame["observation.images.wrist_image"], 15
        )
    if ep == 9 and t == 12:
        frame["observation.state"] = frame["observation.state"] * np.float32(np.nan)
    return frame


def drop_frames_from_timestamps(root, episode, at, frames):
    """Rewrites an episode's timestamps as if the recorder had skipped ``frames`` frames."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    (path,) = (root / "data").rglob("*.parquet")
    table = pq.read_table(path)
    ts = table["timestamp"].to_numpy().copy()
    ep = table["episode_index"].to_numpy()
    fi = table["frame_index"].to_numpy()
    ts[(ep == episode) & (fi >= at)] += frames / 20
    i = table.column_names.index("timestamp")
    pq.write_table(table.set_column(i, "timestamp", pa.array(ts.astype(np.float32))), path)


def test_rules_fire_end_to_end_and_the_report_counts_them(tmp_path, capsys):
    root = write_libero(
        tmp_path / "faulty", episodes=10, length=lambda e: 200 if e == 7 else 30, edit=planted
    )
    drop_frames_from_timestamps(root, episode=6, at=10, frames=5)
    report = convert([Source.from_preset("libero", root)], tmp_path / "out", workers=2)
    d = report.to_dict()["datasets"]["faulty"]
    assert d["kept"] == 2 and d["dropped"] == 8
    assert d["dropped_by"] == {
        cl.BLANK_FRAMES: 1,
        cl.ACTION_JUMP: 1,
        cl.NON_ENGLISH: 1,
        cl.EMPTY_INSTRUCTION: 1,
        cl.TIMESTAMP_MISMATCH: 1,
        cl.ABNORMAL_LENGTH: 1,
        cl.MOTION_BLUR: 1,
        "invalid_values": 1,
    }
    by_ep = {e["episode_index"]: e for e in report.episodes}
    assert by_ep[1]["dropped"] == [cl.BLANK_FRAMES]
    assert by_ep[2]["dropped"] == [cl.ACTION_JUMP] and "state translation" in by_ep[2]["details"][0]
    assert by_ep[3]["dropped"] == [cl.NON_ENGLISH]
    assert by_ep[4]["dropped"] == [cl.EMPTY_INSTRUCTION]
    assert by_ep[6]["dropped"] == [cl.TIMESTAMP_MISMATCH]
    assert "step 9 lasts 0.3 s" in by_ep[6]["details"][0]
    assert by_ep[7]["dropped"] == [cl.ABNORMAL_LENGTH]
    assert by_ep[8]["dropped"] == [cl.MOTION_BLUR] and "wrist_image" in by_ep[8]["details"][0]
    assert (
        by_ep[9]["dropped"] == ["invalid_values"]
        and "states[12, 0] is NaN" in by_ep[9]["details"][0]
    )
    assert by_ep[0]["kept"] and by_ep[5]["kept"]
    table = capsys.readouterr().out
    assert "faulty   dropped  blank_frames" in table and "faulty   kept" in table
    saved = (tmp_path / "out" / "meta" / "abot_cleaning_report.json").read_text()
    assert '"non_english": 1' in saved
