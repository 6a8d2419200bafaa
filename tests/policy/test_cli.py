"""`abot train`, `abot eval` and `abot demo` from the command line."""

import json

import pytest

from abot.cli import main
from abot.demo import parse_cameras
from abot.policy.model import read_policy_file

pytestmark = pytest.mark.slow  # the simulator or whole commands, end to end

TINY = [
    "--set",
    "policy.size=tiny",
    "--set",
    "data.batch_size=8",
    "--set",
    "policy.k_draws=1",
    "--set",
    "log.val_frames=16",
    "--set",
    "log.progress=false",
]


def test_train_then_eval(mw_uniact, tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "train",
        "--data",
        str(mw_uniact),
        "--out",
        str(out),
        *TINY,
        "--set",
        "optim.max_steps=2",
    ]
    assert main(args) == 0
    assert "step_0000002" in capsys.readouterr().out
    assert main(["eval", str(out), "--steps", "2"]) == 0
    text = capsys.readouterr().out
    assert "dataset raw" in text and "embodiment sawyer_metaworld" in text
    assert main(["train", "--config", "nope", "--data", str(mw_uniact)]) == 2
    assert "not a recipe" in capsys.readouterr().err
    assert main(["train", "--data", str(mw_uniact), "--set", "optim.lr=quick"]) == 2
    assert main(["eval", str(tmp_path / "none")]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_demo_runs_end_to_end_at_toy_scale(tmp_path, capsys):
    out = tmp_path / "demo"
    args = [
        "demo",
        "--out",
        str(out),
        "--episodes",
        "2",
        "--eval-episodes",
        "1",
        "--tasks",
        "reach-v3",
        *TINY,
        "--set",
        "optim.max_steps=3",
        "--set",
        "data.workers=0",
    ]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "closed-loop success" in text and "reach-v3" in text and "validation MAE" in text
    summary = json.loads((out / "demo_summary.json").read_text())
    assert summary["closed_loop"]["overall"]["episodes"] == 1
    assert (out / "loss_curves.png").is_file() and list((out / "sampling").glob("*.png"))
    assert list((out / "eval" / "videos").glob("*.gif"))
    # A rerun reuses every finished stage: the recording, the conversion, the checkpoints and
    # the evaluated episodes are not written again, and no file but the run's summary (its
    # times) changes.
    files = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in out.rglob("*") if f.is_file()}
    capsys.readouterr()
    assert main(args) == 0
    text = capsys.readouterr().out
    assert f"{out / 'data' / 'metaworld'} is complete; kept" in text
    assert f"{out / 'data' / 'uniact'} is complete; kept" in text
    again = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in out.rglob("*") if f.is_file()}
    assert again.keys() == files.keys()
    kept = ("data/", "train/checkpoints/", "eval/videos/", "eval/results")
    assert any(str(f.relative_to(out)).startswith(kept[3]) for f in files)
    for f, (mtime, data) in files.items():
        name = str(f.relative_to(out))
        if name != "demo_summary.json":
            assert again[f][1] == data, name
        if name.startswith(kept):
            assert again[f][0] == mtime, name
    assert main([*args, "--cameras", "corner=main"]) == 2  # not what that folder recorded
    assert "was recorded with ['corner', 'behindGripper']" in capsys.readouterr().err
    assert main([*args, "--seed", "1"]) == 2  # nor any other recording setting
    assert "seed: " in capsys.readouterr().err


def test_demo_cameras_are_checked(capsys):
    got = parse_cameras(["corner=main", "topview"])
    assert got == {"corner": "main", "topview": "topview"}
    with pytest.raises(ValueError, match=r"cameras\[1\]: 'side' is not a MetaWorld camera"):
        parse_cameras(["corner", "side=x"])
    with pytest.raises(ValueError, match=r"cameras\[1\]: 'topview=main' repeats"):
        parse_cameras(["corner=main", "topview=main"])
    with pytest.raises(ValueError, match="at least one"):
        parse_cameras([])
    assert main(["demo", "--state", "--cameras", "corner"]) == 2
    assert "--state records no images" in capsys.readouterr().err


def test_state_demo_runs_without_cameras(tmp_path, capsys):
    out = tmp_path / "demo-state"
    args = [
        "demo",
        "--state",
        "--out",
        str(out),
        "--episodes",
        "2",
        "--eval-episodes",
        "1",
        "--tasks",
        "reach-v3",
        *TINY,
        "--set",
        "optim.max_steps=3",
        "--set",
        "data.workers=0",
    ]
    assert main(args) == 0
    assert "privileged state" in capsys.readouterr().out
    summary = json.loads((out / "demo_summary.json").read_text())
    assert summary["closed_loop"]["overall"]["episodes"] == 1
    state = read_policy_file(summary["checkpoint"])
    assert state["policy"]["native_state"] == 39 and state["policy"]["cameras"] == []
    info = json.loads((out / "data" / "metaworld" / "meta" / "info.json").read_text())
    assert not [k for k in info["features"] if k.startswith("observation.images.")]
