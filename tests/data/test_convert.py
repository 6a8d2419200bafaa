"""Conversion: LeRobot sources → UniACT, reloaded by lerobot, values checked against the codec
and Pinocchio, statistics against numpy, resumability after SIGKILL, atomicity, refusals."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pinocchio as pin
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from abot.data.convert import ConversionError, convert
from abot.data.lerobot_io import DatasetFormatError, fixed_list, read_columns, read_info
from abot.data.source import PRESETS_DIR, Source, SourceError, parse_source
from abot.data.stats import load_stats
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
        "dataset_index",
        "source_episode_index",
        "episode_index",
        "frame_index",
        "task_index",
        "subtask_index",
    ]
    return read_columns(root, cols)


def test_lerobot_loads_the_output_back(mix):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, report = mix
    ds = LeRobotDataset(
        "abot/mix", root=out, delta_timestamps={"action": [i / 20 for i in range(4)]}
    )
    counts = report.to_dict()["datasets"]
    assert ds.num_episodes == counts["libero"]["kept"] + counts["aloha"]["kept"] == 9
    assert ds.num_frames == sum(24 + 3 * e for e in range(6)) + 3 * 30
    item = ds[0]
    assert item["action"].shape == (4, 14) and item["observation.state"].shape == (14,)
    assert item["observation.images.main"].shape == (3, 32, 32)
    assert item["task"] == "put the bowl on the plate"
    meta = json.loads((out / "meta" / "abot_sources.json").read_text())
    assert [d["name"] for d in meta["datasets"]] == ["libero", "aloha"]
    assert meta["embodiments"] == ["aloha_vx300s_joints", "franka_panda_osc"]
    assert meta["cameras"] == ["main", "wrist"]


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
                # The sketch's documented bound: 3.1e-5 of the range (issue bar 1e-4).
                assert abs(st[key][j] - np.quantile(x, q)) <= 3.1e-5 * span + 1e-15
    emb = stats["embodiments"]["franka_panda_osc"]["action"].to_dict()
    assert emb["count"] == groups["libero"].to_dict()["count"]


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
from pathlib import Path
import abot.data.convert as c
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
if phase == "stage":
    c._stage = die_after(c._stage)
elif phase == "aggregate":  # every shard written, killed before lerobot's aggregation
    import lerobot.datasets.aggregate as agg
    agg.aggregate_datasets = die_after(agg.aggregate_datasets)
else:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    LeRobotDataset.save_episode = die_after(LeRobotDataset.save_episode)
if __name__ == "__main__":
    writers = 3 if phase == "aggregate" else 1
    src = Source.from_preset("libero", sys.argv[3])
    c.convert([src], sys.argv[4], workers=1, writers=writers, progress=False)
"""


@pytest.mark.parametrize("phase", ["stage", "write", "aggregate"])
def test_a_killed_conversion_resumes_without_losing_or_duplicating(tmp_path, libero_root, phase):
    script = tmp_path / "killer.py"
    script.write_text(textwrap.dedent(KILLER))
    out = tmp_path / "out"
    after = "0" if phase == "aggregate" else "3"
    run = subprocess.run(
        [sys.executable, str(script), phase, after, str(libero_root), str(out)],
        capture_output=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        timeout=300,
    )
    assert run.returncode == -9, run.stderr.decode()[-2000:]
    assert not out.exists()  # a partial output is never taken for a complete one
    partial = tmp_path / "out.partial"
    staged = sorted(partial.glob("staging/*/*.npz"))
    assert len(staged) == (3 if phase == "stage" else 6)
    assert not list(partial.glob("staging/*/*.tmp*"))
    writers = None
    if phase == "aggregate":
        shards = sorted(p for p in (partial / "shards").iterdir() if p.is_dir())
        assert len(shards) == 3 and not list((partial / "shards").glob("*.tmp"))
        shutil.rmtree(shards[1])  # as if killed while writing it: that one is written again
        writers = 3
    convert(
        [Source.from_preset("libero", libero_root)], out, workers=1, writers=writers, progress=False
    )
    assert not partial.exists()
    ref = tmp_path / "ref"
    convert([Source.from_preset("libero", libero_root)], ref, workers=2, progress=False)
    a, b = uniact_rows(out), uniact_rows(ref)
    assert a.equals(b)
    assert a["source_episode_index"].to_numpy().tolist() == sorted(
        a["source_episode_index"].to_numpy().tolist()
    )
    assert len(np.unique(a["episode_index"].to_numpy())) == 6


def test_a_different_conversion_into_the_same_partial_is_refused(tmp_path, libero_root, aloha_root):
    import fcntl

    (tmp_path / "out.partial").mkdir()
    (tmp_path / "out.partial" / "plan.json").write_text("{}")
    with pytest.raises(ConversionError, match="different or unreadable conversion"):
        convert([Source.from_preset("libero", libero_root)], tmp_path / "out", progress=False)
    # Staged with one action column, resumed with another: refused, naming what changed.
    src = Source.from_preset("aloha", aloha_root)
    script = tmp_path / "killer.py"
    script.write_text(textwrap.dedent(KILLER).replace('"libero"', '"aloha"'))
    subprocess.run(
        [sys.executable, str(script), "stage", "1", str(aloha_root), str(tmp_path / "o2")],
        capture_output=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        timeout=300,
    )
    other = Source(**{**src.__dict__, "action_key": "observation.state"})
    with pytest.raises(ConversionError, match=r"differs in: sources\)"):
        convert([other], tmp_path / "o2", progress=False)
    # A second run while the first holds the partial output is refused.
    with open(tmp_path / "o2.partial" / "lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(ConversionError, match="in use by another conversion"):
            convert([src], tmp_path / "o2", progress=False)


def test_ambiguous_or_mismatched_sources_are_refused_before_writing(
    tmp_path, libero_root, aloha_root
):
    with pytest.raises(SourceError, match=r"aloha: .*shape \[14\], the spec describes 7"):
        convert([Source.from_preset("libero", aloha_root)], tmp_path / "o", progress=False)
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.partial").exists()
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
    assert "observation.images.wrist" not in read_info(tmp_path / "ex")["features"]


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


@pytest.mark.filterwarnings("ignore:The video decoding and encoding capabilities:UserWarning")
def test_video_sources_convert_frame_exactly_to_their_decoded_frames(tmp_path):
    from abot.data.fixtures import write_libero
    from abot.data.lerobot_io import EpisodeReader, read_episodes

    root = write_libero(tmp_path / "vid", episodes=2, length=12, videos=True)
    info = read_info(root)
    rep = convert([Source.from_preset("libero", root)], tmp_path / "out", workers=1, progress=False)
    assert rep.to_dict()["datasets"]["vid"]["kept"] == 2
    reader = EpisodeReader(root, info, read_episodes(root, info))
    frames = reader.images(1, "observation.images.image", np.arange(12))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ref = LeRobotDataset("x/vid", root=root, video_backend="pyav")
    got = ref[12]["observation.images.image"].numpy()  # (3, H, W) float in [0, 1]
    assert np.abs(got.transpose(1, 2, 0) * 255 - frames[0]).max() <= 1.0
    table = pq.read_table(next((tmp_path / "out" / "data").rglob("*.parquet")))
    assert table.num_rows == 24
    from abot.data.loader import UniActDataset

    stored = UniActDataset(tmp_path / "out")[12]["observation.images.main"].numpy()
    assert np.array_equal(stored.transpose(1, 2, 0), frames[0])  # PNG: lossless


def test_sharded_writing_equals_one_writer(tmp_path, mix, libero_root, aloha_root):
    out, _ = mix
    libero = Source.from_preset("libero", libero_root)
    libero = Source(**{**libero.__dict__, "subtasks": "meta/subtasks.jsonl"})
    sharded = tmp_path / "sharded"
    convert(
        [libero, Source.from_preset("aloha", aloha_root)],
        sharded,
        workers=2,
        writers=3,
        progress=False,
    )
    a, b = uniact_rows(sharded), uniact_rows(out)
    assert a.equals(b)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    x, y = LeRobotDataset("a/s", root=sharded), LeRobotDataset("a/o", root=out)
    assert x.num_episodes == y.num_episodes == 9
    for i in (0, 100, len(x) - 1):
        assert x[i]["task"] == y[i]["task"]
        assert (x[i]["observation.images.main"] == y[i]["observation.images.main"]).all()


def test_the_template_preset_converts_its_schema(tmp_path):
    from abot.data.fixtures import write_template

    root = write_template(tmp_path / "mine")
    out = tmp_path / "out"
    convert([Source.from_preset("template", root)], out, workers=1, progress=False)
    src = read_columns(root, ["action", "observation.state"])
    a = fixed_list(src, "action")
    s = fixed_list(src, "observation.state")
    u = fixed_list(read_columns(out, ["action"]), "action")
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
    assert main([*args, "--clean", "max_length_z=0.5"]) == 0
    printed = capsys.readouterr().out
    assert "libero   dropped  abnormal_length" in printed  # the override took effect
    assert read_info(out)["total_episodes"] < 6
    assert main([*args, "--clean", "max_step=1"]) == 2
    assert "--clean 'max_step=1': expected KEY=VALUE with KEY one of" in capsys.readouterr().err
    assert main(["convert", "nope:/x", "--out", str(tmp_path / "x")]) == 2
