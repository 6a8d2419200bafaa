"""Conversion: LeRobot sources → a UniACT mix, members reloaded by lerobot, values checked
against the codec and Pinocchio, statistics against numpy, frames bit for bit against the
sources', resumability after SIGKILL, task layouts, atomicity, refusals."""

import hashlib
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from abot.data import cleaning as cl
from abot.data.convert import ConversionError, convert
from abot.data.lerobot_io import DatasetFormatError, fixed_list, read_columns, read_info
from abot.data.source import PRESETS_DIR, Source, SourceError, parse_source
from abot.data.stats import load_stats
from abot.data.uniact import mix_columns
from abot_core.codec import to_unified, unified_state
from abot_core.rotation import rotvec_continuous


def tree_digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def uniact_rows(root):
    cols = [
        "action",
        "observation.state",
        "action_mask",
        "source_episode_index",
        "episode_index",
        "frame_index",
        "task_index",
        "subtask_index",
    ]
    return mix_columns(root, cols)


def same_output(a, b):
    """Two conversions wrote the same mix: every file's bytes but the parquet files', whose
    rows must be equal (parquet records the writer's version and row groups)."""
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for f in files:
        if f.suffix == ".parquet":
            import pyarrow.parquet as pq

            assert pq.read_table(a / f).equals(pq.read_table(b / f)), f
        else:
            assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_lerobot_loads_every_member_back(mix):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, report = mix
    counts = report.to_dict()["datasets"]
    lib = LeRobotDataset(
        "abot/libero",
        root=out / "datasets" / "libero",
        delta_timestamps={"action": [i / 20 for i in range(4)]},
    )
    alo = LeRobotDataset("abot/aloha", root=out / "datasets" / "aloha")
    assert lib.num_episodes == counts["libero"]["kept"] == 6
    assert alo.num_episodes == counts["aloha"]["kept"] == 3
    assert lib.num_frames == sum(24 + 3 * e for e in range(6)) and alo.num_frames == 90
    assert (lib.fps, alo.fps) == (20, 50)  # each member keeps its source's rate
    item = lib[0]
    assert item["action"].shape == (4, 14) and item["observation.state"].shape == (14,)
    assert item["observation.images.main"].shape == (3, 32, 32)
    assert item["task"] == "put the bowl on the plate"
    assert alo[0]["observation.images.main"].shape == (3, 32, 32)
    meta = json.loads((out / "meta" / "abot_sources.json").read_text())
    assert meta["format"] == "uniact-2"
    assert [d["name"] for d in meta["datasets"]] == ["libero", "aloha"]
    assert [d["path"] for d in meta["datasets"]] == ["datasets/libero", "datasets/aloha"]
    assert meta["embodiments"] == ["aloha_vx300s_joints", "franka_panda_osc"]
    assert meta["cameras"] == ["main", "wrist"]
    # lerobot's own stats.json: exact over every dim of every frame.
    a = fixed_list(read_columns(out / "datasets" / "aloha", ["action"]), "action")
    st = json.loads((out / "datasets" / "aloha" / "meta" / "stats.json").read_text())["action"]
    assert np.allclose(st["mean"], a.mean(0), atol=1e-12) and st["min"] == a.min(0).tolist()


def test_unified_columns_equal_the_codec_on_the_source(mix, libero_root, aloha_root):
    out, _ = mix
    rows = uniact_rows(out)
    ds = rows["dataset_index"].to_numpy()
    src_ep = rows["source_episode_index"].to_numpy()
    canonical_flips = 0
    for d, (root, preset) in enumerate([(libero_root, "libero"), (aloha_root, "aloha")]):
        spec = Source.from_preset(preset, root).spec
        src = read_columns(root, ["action", "observation.state", "episode_index"])
        for ep in np.unique(src["episode_index"].to_numpy()):
            sel = src["episode_index"].to_numpy() == ep
            a = fixed_list(src, "action")[sel]
            s = fixed_list(src, "observation.state")[sel]
            mine = (ds == d) & (src_ep == ep)
            u, mask = to_unified(a, s, spec)
            assert np.array_equal(fixed_list(rows, "action")[mine], u)
            want = unified_state(s, spec)
            for o in (3, 10):  # stored continuous in time within the episode
                want[:, o : o + 3] = rotvec_continuous(want[:, o : o + 3])
            got = fixed_list(rows, "observation.state")[mine]
            assert np.array_equal(got, want)
            if d == 0:  # LIBERO's gripper points down (near pi about x): no flips
                step = np.linalg.norm(np.diff(got[:, 10:13], axis=0), axis=1)
                flips = np.linalg.norm(np.diff(unified_state(s, spec)[:, 10:13], axis=0), axis=1)
                assert step.max() < 1.5  # the fixture turns at most 0.87 rad per step
                canonical_flips += int((flips > 3).sum())
            assert (fixed_list(rows, "action_mask", bool)[mine] == mask).all()
    assert canonical_flips > 0  # the canonical form would have flipped


def test_aloha_states_match_pinocchio_forward_kinematics(mix, aloha_root):
    out, _ = mix
    rows = uniact_rows(out)
    mine = rows["dataset_index"].to_numpy() == 1
    st = fixed_list(rows, "observation.state")[mine]
    q = fixed_list(read_columns(aloha_root, ["observation.state"]), "observation.state")
    model = pin.buildModelFromUrdf(str(PRESETS_DIR / "vx300s.urdf"))
    data = model.createData()
    tip = model.getFrameId("gripper_link")
    for t in range(0, len(q), 7):
        for o in (0, 7):
            pin.framesForwardKinematics(model, data, q[t, o : o + 6])
            m = data.oMf[tip]
            assert np.abs(st[t, o : o + 3] - m.translation).max() <= 1e-10
            rv = Rotation.from_matrix(m.rotation).as_rotvec()
            assert np.abs(st[t, o + 3 : o + 6] - rv).max() <= 1e-10
            assert st[t, o + 6] == pytest.approx(1 - q[t, o + 6], abs=1e-7)  # 1 open -> 0


def test_statistics_equal_numpy_on_the_pooled_frames(mix):
    out, _ = mix
    rows = uniact_rows(out)
    a = fixed_list(rows, "action")
    mask = fixed_list(rows, "action_mask", bool)
    ds = rows["dataset_index"].to_numpy()
    stats = load_stats(out)
    groups = {
        "libero": stats["datasets"]["libero"]["action"],
        "overall": stats["overall"]["action"],
    }
    for name, sel in (("libero", ds == 0), ("overall", np.ones(len(ds), bool))):
        st = groups[name].to_dict()
        for j in range(14):
            x = a[sel][mask[sel][:, j], j]
            if len(x) == 0:
                assert st["count"][j] == 0 and st["mean"][j] is None
                continue
            span = x.max() - x.min()
            assert st["count"][j] == len(x)
            assert st["mean"][j] == pytest.approx(x.mean(), abs=1e-12)
            assert st["std"][j] == pytest.approx(x.std(), abs=1e-12)
            assert (st["min"][j], st["max"][j]) == (x.min(), x.max())
            for key, q in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
                # The sketch's documented bound: 3.1e-5 of the range (the bar: 1e-4).
                assert abs(st[key][j] - np.quantile(x, q)) <= 3.1e-5 * span + 1e-15
    emb = stats["embodiments"]["franka_panda_osc"]["action"].to_dict()
    assert emb["count"] == groups["libero"].to_dict()["count"]
    # The datasets' sketches (kept apart from what the loader reads) merge to the overall ones.
    from abot_core.codec import NormStats

    sk = {
        n: NormStats.load(out / "meta" / "abot_sketches" / f"{n}.action.json")
        for n in ("libero", "aloha")
    }
    assert sk["libero"].to_dict() == groups["libero"].to_dict()
    assert sk["libero"].merge(sk["aloha"]).to_dict() == groups["overall"].to_dict()


def test_subtask_instructions_are_frame_aligned(mix):
    out, report = mix
    rows = uniact_rows(out)
    meta = json.loads((out / "meta" / "abot_sources.json").read_text())
    assert meta["subtasks"] == ["reach for the bowl", "place it on the plate"]
    sel = (rows["dataset_index"].to_numpy() == 0) & (rows["source_episode_index"].to_numpy() == 0)
    sub = rows["subtask_index"].to_numpy()[sel]
    assert sub.tolist() == [0] * 10 + [1] * 14
    other = rows["subtask_index"].to_numpy()[rows["source_episode_index"].to_numpy() == 1]
    assert (other == -1).all()  # the garbled annotation was dropped, the episode kept
    rec = next(e for e in report.episodes if e["dataset"] == "libero" and e["episode_index"] == 1)
    assert rec["kept"] and "subtask_dropped" in rec["refined"]


def test_conversion_never_writes_into_sources(tmp_path, libero_root):
    before = tree_digest(libero_root)
    convert(
        [Source.from_preset("libero", libero_root)], tmp_path / "out", workers=1, progress=False
    )
    assert tree_digest(libero_root) == before
    with pytest.raises(ConversionError, match="overlaps source"):
        convert([Source.from_preset("libero", libero_root)], libero_root / "inside", progress=False)
    with pytest.raises(ConversionError, match="already exists"):
        convert([Source.from_preset("libero", libero_root)], tmp_path / "out", progress=False)


KILLER = """
import os, signal, sys
import abot.data.stage as stage
import abot.data.uniact as uniact
from abot.data.convert import convert
from abot.data.source import Source
phase, after = sys.argv[1], int(sys.argv[2])
calls = [0]
def die_after(fn):
    def wrapped(*a, **k):
        if calls[0] == after:
            os.kill(os.getpid(), signal.SIGKILL)
        calls[0] += 1
        return fn(*a, **k)
    return wrapped
if phase == "task":  # inside a task, between two episodes
    stage._episode = die_after(stage._episode)
else:  # while the finished tasks' parts are being written out
    uniact.MemberWriter._write = die_after(uniact.MemberWriter._write)
if __name__ == "__main__":
    src = Source.from_preset(sys.argv[5], sys.argv[3])
    convert([src], sys.argv[4], workers=1, episodes_per_task=2, progress=False)
"""


def kill(tmp_path, phase, after, root, out, preset="libero"):
    script = tmp_path / "killer.py"
    script.write_text(textwrap.dedent(KILLER))
    return subprocess.run(
        [sys.executable, str(script), phase, str(after), str(root), str(out), preset],
        capture_output=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        timeout=300,
    )


@pytest.mark.parametrize("phase", ["task", "finish"])
def test_a_killed_conversion_resumes_without_losing_or_duplicating(tmp_path, libero_root, phase):
    out = tmp_path / "out"
    run = kill(tmp_path, phase, 3 if phase == "task" else 1, libero_root, out)
    assert run.returncode == -9, run.stderr.decode()[-2000:]
    assert not out.exists()  # a partial output is never taken for a complete one
    partial = tmp_path / "out.partial"
    records = sorted(partial.glob("parts/*.json"))
    assert len(records) == (1 if phase == "task" else 3)  # 3 tasks of 2 episodes
    assert not list(partial.glob("parts/*.tmp"))
    if phase == "finish":
        assert (partial / "out" / "datasets").is_dir()  # killed half-written
    convert(
        [Source.from_preset("libero", libero_root)],
        out,
        workers=1,
        episodes_per_task=2,
        progress=False,
    )
    assert not partial.exists()
    ref = tmp_path / "ref"  # one task, in another process
    convert([Source.from_preset("libero", libero_root)], ref, workers=2, progress=False)
    same_output(out, ref)
    a = uniact_rows(out)
    assert a["source_episode_index"].to_numpy().tolist() == sorted(
        a["source_episode_index"].to_numpy().tolist()
    )
    assert len(np.unique(a["episode_index"].to_numpy())) == 6


def test_two_local_tasks_equal_one_task(tmp_path, mix, libero_root, aloha_root):
    out, _ = mix
    libero = Source.from_preset("libero", libero_root)
    libero = Source(**{**libero.__dict__, "subtasks": "meta/subtasks.jsonl"})
    split = tmp_path / "split"  # LIBERO in two tasks, run by two processes at once
    convert(
        [libero, Source.from_preset("aloha", aloha_root)],
        split,
        workers=2,
        episodes_per_task=3,
        progress=False,
    )
    same_output(split, out)


def test_a_different_conversion_into_the_same_partial_is_refused(tmp_path, libero_root, aloha_root):
    import fcntl

    (tmp_path / "out.partial").mkdir()
    (tmp_path / "out.partial" / "plan.json").write_text("{}")
    with pytest.raises(ConversionError, match="different or unreadable conversion"):
        convert([Source.from_preset("libero", libero_root)], tmp_path / "out", progress=False)
    # Killed with one action column, resumed with another: refused, naming what changed.
    src = Source.from_preset("aloha", aloha_root)
    assert kill(tmp_path, "task", 1, aloha_root, tmp_path / "o2", "aloha").returncode == -9
    other = Source(**{**src.__dict__, "action_key": "observation.state"})
    with pytest.raises(ConversionError, match=r"differs in: sources\)"):
        convert([other], tmp_path / "o2", episodes_per_task=2, progress=False)
    with pytest.raises(ConversionError, match=r"differs in: tasks\)"):  # another task layout
        convert([src], tmp_path / "o2", episodes_per_task=3, progress=False)
    # A second run while the first holds the partial output is refused.
    with open(tmp_path / "o2.partial" / "lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(ConversionError, match="in use by another conversion"):
            convert([src], tmp_path / "o2", episodes_per_task=2, progress=False)


def test_ambiguous_missing_or_mismatched_sources_are_refused_before_writing(
    tmp_path, libero_root, aloha_root
):
    with pytest.raises(
        SourceError, match=r"aloha: ambiguous_spec: .*shape \[14\], the spec describes 7"
    ):
        convert([Source.from_preset("libero", aloha_root)], tmp_path / "o", progress=False)
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.partial").exists()
    # A missing or unreadable root has its own reason, and every refused source is named.
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError) as e:
        convert(
            [
                Source.from_preset("libero", tmp_path / "nowhere"),
                Source.from_preset("libero", tmp_path / "empty"),
            ],
            tmp_path / "o",
            progress=False,
        )
    assert "nowhere: missing_source: " in str(e.value) and "no such folder" in str(e.value)
    assert "empty: missing_source: " in str(e.value) and "no meta/info.json" in str(e.value)
    broken = tmp_path / "broken"
    (broken / "meta").mkdir(parents=True)
    (broken / "meta" / "info.json").write_text("{not json")
    with pytest.raises(SourceError, match=r"broken: unreadable_source: .*unreadable"):
        convert([Source.from_preset("libero", broken)], tmp_path / "o", progress=False)
    # A spec that leaves a rotation's representation open is refused, not guessed.
    f = tmp_path / "src.toml"
    f.write_text(
        f'root = "{libero_root}"\npreset = "libero"\n[spec]\naction_dim = 7\nstate_dim = 8\n'
        '[[spec.arms]]\nside = "right"\n'
        'action = { type = "delta", frame = "base", position = [0, 3], rotation = [3, 6] }\n'
        'state = { type = "pose", position = [0, 3], rotation = [3, 6], repr = "rotvec" }\n'
        "gripper = { action = 6, open = -1.0, closed = 1.0 }\n"
    )
    with pytest.raises(SourceError, match=r"ambiguous or invalid action spec: .*repr"):
        Source.load(f)
    # Cameras the source neither keeps nor excludes.
    src = Source.from_preset("libero", libero_root)
    partial = Source(**{**src.__dict__, "cameras": {"observation.images.image": "main"}})
    with pytest.raises(SourceError, match=r"wrist_image'\] are neither kept nor excluded"):
        partial.check()
    excluded = Source(
        **{**partial.__dict__, "exclude_cameras": ("observation.images.wrist_image",)}
    )
    rep = convert([excluded], tmp_path / "ex", workers=1, progress=False)
    assert rep.to_dict()["datasets"]["libero"]["refined_by"] == {"excluded_camera": 6}
    feats = read_info(tmp_path / "ex" / "datasets" / "libero")["features"]
    assert "observation.images.main" in feats and "observation.images.wrist" not in feats
    bad = Source(**{**src.__dict__, "name": "a/b"})
    with pytest.raises(ConversionError, match="dataset name 'a/b'"):
        convert([bad], tmp_path / "n", progress=False)


def test_v2_datasets_are_detected_with_the_conversion_command(tmp_path):
    root = tmp_path / "old_ds"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(DatasetFormatError) as e:
        read_info(root)
    assert (
        "python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 "
        f"--repo-id=old_ds --root={tmp_path} --push-to-hub=false"
    ) in str(e.value)
    with pytest.raises(DatasetFormatError, match="no meta/info.json"):
        read_info(tmp_path)


def test_source_arguments_and_files(tmp_path, libero_root):
    assert parse_source(f"libero:{libero_root}").root == libero_root.resolve()
    with pytest.raises(SourceError, match="expected PRESET:ROOT"):
        parse_source("nope:/x")
    f = tmp_path / "mine.toml"
    f.write_text(
        f'preset = "aloha"\nroot = "{libero_root}"\nname = "x"\n[source]\nembodiment = "e"\n'
    )
    s = Source.load(f)
    assert (s.name, s.embodiment, s.spec.action_dim) == ("x", "e", 14)
    f.write_text('root = "r"\n[source]\nembodiment = "e"\n')
    with pytest.raises(
        SourceError, match="no \\[spec\\]; the meaning of its actions is never guessed"
    ):
        Source.load(f)
    f.write_text('root = "r"\npreset = "libero"\n[source]\nbogus = 1\n')
    with pytest.raises(SourceError, match="unknown \\[source\\] fields \\['bogus'\\]"):
        Source.load(f)
    template = Source.load(PRESETS_DIR / "template.toml")
    assert template.spec.action_dim == 8 and template.cameras == {
        "observation.images.front": "main"
    }


def fixture_with_drops(root, videos):
    """6 episodes of 12 frames over several data and video files; episode 2 is too long and
    episode 4's first camera is black, so cleaning drops both."""
    from abot.data.fixtures import write_libero

    def black(ep, t, frame):
        if ep == 4:
            frame["observation.images.image"] = np.zeros_like(frame["observation.images.image"])
        return frame

    return write_libero(
        root,
        episodes=6,
        length=lambda e: 60 if e == 2 else 12,
        size=32,
        videos=videos,
        edit=black,
        file_mb=0.004,
        video_mb=0.01,
    )


# lerobot's pyav backend goes through torchvision's deprecated video reader.
TORCHVISION_VIDEO = "ignore:The video decoding and encoding capabilities:UserWarning"


@pytest.mark.filterwarnings(TORCHVISION_VIDEO)
@pytest.mark.parametrize("videos", [True, False], ids=["video", "png"])
def test_frames_are_the_sources_bit_for_bit(tmp_path, videos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from abot.data.loader import UniActDataset

    root = fixture_with_drops(tmp_path / "src", videos)
    if videos:
        assert len(list((root / "videos" / "observation.images.image").rglob("*.mp4"))) >= 2
    assert len(list((root / "data").rglob("*.parquet"))) >= 2
    out = tmp_path / "out"
    rep = convert(
        [Source.from_preset("libero", root)], out, workers=2, episodes_per_task=2, progress=False
    )
    by = {e["episode_index"]: e for e in rep.episodes}
    assert [e for e in by if not by[e]["kept"]] == [2, 4]
    assert by[2]["dropped"] == ["abnormal_length"] and by[4]["dropped"] == ["blank_frames"]
    member = out / "datasets" / "src"
    backend = {"video_backend": "pyav"} if videos else {}
    a = LeRobotDataset("x/src", root=root, **backend)
    b = LeRobotDataset("x/out", root=member, **backend)
    ours = UniActDataset(out)
    assert ours.decoders["main"].backend == "torchcodec"  # the loader's, when FFmpeg is there
    assert b.num_episodes == 4 and len(b) == len(ours) == 48
    src_rows = {}  # (source episode, frame) -> source dataset index
    for i in range(len(a)):
        item = a.hf_dataset[i]
        src_rows[int(item["episode_index"]), int(item["frame_index"])] = i
    for j in range(len(b)):
        y = b[j]
        x = a[src_rows[int(y["source_episode_index"]), int(y["frame_index"])]]
        mine = ours.get_batch([j])
        for src_key, cam in (("image", "main"), ("wrist_image", "wrist")):
            assert torch_equal(x[f"observation.images.{src_key}"], y[f"observation.images.{cam}"])
            got = mine[f"observation.images.{cam}"][0]  # (3, H, W) uint8
            want = (y[f"observation.images.{cam}"].numpy() * 255).round().astype(np.uint8)
            assert np.array_equal(got, want), (j, cam)
    if videos:  # the encoded streams themselves are the source's
        for f in (member / "videos").rglob("*.mp4"):
            cam = {"main": "image", "wrist": "wrist_image"}[f.parts[-3].split(".")[-1]]
            src = root / "videos" / f"observation.images.{cam}" / f.parts[-2] / f.name
            assert f.read_bytes() == src.read_bytes()
    else:  # and the PNG bytes
        import pyarrow.parquet as pq

        def pngs(folder, key):
            tables = [pq.read_table(p, columns=[key]) for p in sorted(folder.rglob("*.parquet"))]
            return {bytes(v["bytes"]) for t in tables for v in t[key].to_pylist()}

        assert pngs(member / "data", "observation.images.main") < pngs(
            root / "data", "observation.images.image"
        )


def torch_equal(x, y):
    import torch

    return bool(torch.equal(x, y))


@pytest.mark.filterwarnings(TORCHVISION_VIDEO)
@pytest.mark.parametrize("codec", ["h264", "av1"])
def test_reencoding_is_an_option(tmp_path, codec):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from abot.data.fixtures import write_libero
    from abot.data.images import resize
    from abot.data.plan import Reencode

    root = write_libero(tmp_path / "src", episodes=3, length=10, size=48)  # PNG images
    out = tmp_path / "out"
    convert(
        [Source.from_preset("libero", root)],
        out,
        reencode=Reencode(32, codec),
        episodes_per_task=2,
        progress=False,
    )
    member = out / "datasets" / "src"
    info = read_info(member)
    feat = info["features"]["observation.images.main"]
    assert feat["dtype"] == "video" and feat["shape"] == [32, 32, 3]
    assert feat["info"]["video.codec"] == codec
    a = LeRobotDataset("x/src", root=root)
    b = LeRobotDataset("x/out", root=member, video_backend="pyav")
    assert len(b) == 30

    def grey_at(ds, key, i, resized):
        img = (ds[i][key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
        return cl.grey(resize(img[None], 32)[0] if resized else img)

    # Lossy, and the fixture's random 4-pixel colour blocks are a worst case for 4:2:0 chroma,
    # so compare grey levels: each decoded frame is its own source frame (resized), well
    # closer to it than to the neighbours it is one pixel shifted from.
    for i in (0, 9, 10, 29):
        got = grey_at(b, "observation.images.main", i, False)
        err = {
            j: np.abs(got - grey_at(a, "observation.images.image", j, True)).mean()
            for j in (i - 1, i, i + 1)
            if 0 <= j < 30
        }
        assert err[i] < 10 and all(err[i] < 0.6 * e for j, e in err.items() if j != i), err


def test_the_template_preset_converts_its_schema(tmp_path):
    from abot.data.fixtures import write_template

    root = write_template(tmp_path / "mine")
    out = tmp_path / "out"
    convert([Source.from_preset("template", root)], out, workers=1, progress=False)
    src = read_columns(root, ["action", "observation.state"])
    a = fixed_list(src, "action")
    s = fixed_list(src, "observation.state")
    u = fixed_list(mix_columns(out, ["action"]), "action")
    r = Rotation.from_quat(s[:, 3:7])
    # scipy: the step from the state's pose to the commanded one, in the end-effector frame.
    assert np.abs(u[:, 7:10] - r.inv().apply(a[:, :3] - s[:, :3])).max() <= 1e-12
    assert (
        np.abs(u[:, 10:13] - (r.inv() * Rotation.from_quat(a[:, 3:7])).as_rotvec()).max() <= 1e-12
    )
    assert np.abs(u[:, 13] - a[:, 7] / 0.08).max() <= 1e-6
    assert (u[:, :7] == 0).all()


def test_the_convert_command(tmp_path, libero_root, capsys):
    from abot.cli import main

    out = tmp_path / "cli"
    args = ["convert", f"libero:{libero_root}", "--out", str(out), "--workers", "1"]
    assert main([*args, "--set", "max_length_z=0.5"]) == 0
    printed = capsys.readouterr().out
    assert "libero   dropped  abnormal_length" in printed  # the override took effect
    assert read_info(out / "datasets" / "libero")["total_episodes"] < 6
    assert main([*args, "--set", "max_step=1"]) == 2
    assert "--set 'max_step=1': no setting max_step; known: min_english_confidence" in (
        capsys.readouterr().err
    )
    assert main(["convert", "nope:/x", "--out", str(tmp_path / "x")]) == 2
    assert main(["convert", "libero:/nonexistent", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "nonexistent: missing_source: /nonexistent: no such folder" in err
    assert "ambiguous_spec" not in err


def test_both_decoders_serve_the_same_frames(tmp_path):
    import av

    from abot.data.fixtures import write_libero
    from abot.data.video import VideoError, VideoFrames

    root = write_libero(tmp_path / "src", episodes=2, length=12, size=32, videos=True, fps=10)
    (path,) = sorted(root.rglob("observation.images.image/**/*.mp4"))
    with av.open(str(path)) as c:
        n = c.streams.video[0].frames
    times = np.array([5, 0, 5, n - 1, 3, 17]) / 10  # out of order, repeated, the last
    pyav, tc = VideoFrames(backend="pyav"), VideoFrames(backend="torchcodec")
    a, b = pyav.frames(path, times), tc.frames(path, times)
    assert len(a) == len(b) == 6 and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], a[1])  # different frames, not one served twice
    for dec in (pyav, tc):
        with pytest.raises(VideoError, match=r"no frame within 0.0001 s of 0\.\d+ s"):
            dec.frames(path, [0.05])  # between two frames at 10 fps
    with pytest.raises(ValueError, match="backend must be"):
        VideoFrames(backend="ffmpeg")
