"""``abot demo`` (``make demo``): the whole job on one machine, downloading nothing.

1. record MetaWorld's MT10 with the scripted experts (two 64×64 cameras: an oblique view of
   the scene and one that moves with the hand; ``--cameras`` picks others),
2. convert it to a UniACT dataset (cleaning, exact statistics),
3. draw the sampling diagnostics,
4. train the "small" AML policy as a VLA — camera images + proprioception (the hand's pose
   and gripper, no object state) + instruction,
5. evaluate it: validation MAE and closed-loop success with Wilson intervals,
6. write the plots (loss curves, sampling diagnostics, rollout GIFs) and a summary to
   ``runs/demo/``.

With ``--state`` (``runs/demo-state/``) the same job runs on privileged state instead:
nothing is rendered, and the policy sees MetaWorld's whole 39-D observation — the objects'
poses and the goal included — as one token (``observation.native_state``), with the
proprioception and the instruction. It is the floor to compare the image policy against.

Every stage resumes: a rerun skips what is complete and continues what is not. The result is
deterministic per seed.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from abot.keys import IMAGE_PREFIX
from abot.sim.metaworld_suite import TRAIN_TASKS

# An oblique view of the whole scene, and one that rides with the hand (`behindGripper`
# tracks the hand's position at a fixed orientation): in it the puck and the goal appear where
# they are relative to the gripper, which is what reach, push and pick-place must find. The top
# view it replaced hid the puck under the arm (docs/results.md: 71 against 61/100).
CAMERAS = {"corner": "main", "behindGripper": "wrist"}


def _stage(name: str) -> None:
    print(f"\n== {name} ==", flush=True)


def plot_losses(metrics: Path, out: Path) -> Path:
    """Training loss (log scale) and validation MAE against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "validation" in r and r["validation"]]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for key in ("flow", "fast", "mlp"):
        pts = [(r["step"], r[key]) for r in train if key in r]
        if pts:
            axes[0].plot(*zip(*pts, strict=True), label=key)
    axes[0].set(yscale="log", xlabel="step", ylabel="training loss", title="training loss")
    axes[0].legend()
    if val:
        for key in ("mae_pos", "mae_grip"):
            axes[1].plot(
                [r["step"] for r in val],
                [r["validation"]["overall"][key] for r in val],
                marker="o",
                label=key,
            )
    axes[1].set(
        yscale="log",
        xlabel="step",
        ylabel="MAE (m / gripper 0-1)",
        title="validation MAE (unified units)",
    )
    axes[1].legend()
    fig.tight_layout()
    path = out / "loss_curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parse_cameras(items: Sequence[str]) -> dict[str, str]:
    """``SIM[=NAME]`` items (``--cameras``) → {MetaWorld camera: dataset camera name}."""
    from abot.sim.metaworld_suite import CAMERAS as SIM_CAMERAS

    cameras: dict[str, str] = {}
    for i, item in enumerate(items):
        sim, _, name = item.partition("=")
        name = name or sim
        if sim not in SIM_CAMERAS:
            raise ValueError(
                f"cameras[{i}]: {sim!r} is not a MetaWorld camera; one of {', '.join(SIM_CAMERAS)}"
            )
        if sim in cameras or name in cameras.values():
            raise ValueError(f"cameras[{i}]: {item!r} repeats a camera or a name")
        cameras[sim] = name
    if not cameras:
        raise ValueError("cameras: give at least one, e.g. corner=main")
    return cameras


def run(
    out: str | Path = "runs/demo",
    episodes: int = 20,
    eval_episodes: int = 10,
    seed: int = 0,
    workers: int = 2,
    overrides: list[str] | None = None,
    tasks: tuple[str, ...] = tuple(TRAIN_TASKS),
    state: bool = False,
    noise: float = 0.0,
    cameras: dict[str, str] | None = None,
) -> int:
    from abot.data.convert import convert
    from abot.data.loader import UniActDataset
    from abot.data.sampling import FrameIndex
    from abot.data.sampling_report import write_report
    from abot.data.source import parse_source
    from abot.keys import META_SIM
    from abot.policy.config import RECIPES, override
    from abot.policy.train import train
    from abot.policy.validation import mae_table, validation_mae
    from abot.sim.evaluate import closed_loop, table
    from abot.sim.record import record

    out = Path(out)
    t0 = time.perf_counter()
    times: dict[str, float] = {}
    raw, uni = out / "data" / "metaworld", out / "data" / "uniact"
    if state and cameras:
        raise ValueError("cameras: --state records no images; leave --cameras out")
    cameras = {} if state else dict(cameras or CAMERAS)
    _stage(
        f"1. record {len(tasks)} MetaWorld tasks with the scripted experts "
        f"({episodes} episodes per task)"
    )
    t = time.perf_counter()
    if (raw / META_SIM).is_file():
        meta = json.loads((raw / META_SIM).read_text())
        recorded = {
            "tasks": list(meta["per_task"]),
            "cameras": meta["cameras"],
            "seed": meta["seed"],
            "noise": meta.get("noise", 0.0),
            "episodes": max(c["attempted"] for c in meta["per_task"].values()),
        }
        wanted = {
            "tasks": list(tasks),
            "cameras": list(cameras),
            "seed": seed,
            "noise": noise,
            "episodes": episodes,
        }
        for key, value in wanted.items():
            if recorded[key] != value:
                raise ValueError(
                    f"{key}: {raw} was recorded with {recorded[key]}, not {value}; "
                    "choose another --out"
                )
        print(f"{raw} is complete; kept")
    else:
        record(
            "metaworld",
            list(tasks),
            episodes,
            raw,
            cameras=list(cameras),
            size=64,
            seed=seed,
            noise=noise,
            workers=workers,
        )
    times["record"] = time.perf_counter() - t
    _stage("2. convert to UniACT")
    t = time.perf_counter()
    if not (uni / "meta" / "abot_stats.json").is_file():
        src = parse_source(f"metaworld:{raw}")
        keys = {f"{IMAGE_PREFIX}{c}": name for c, name in cameras.items()}
        kept = tuple(c for c in src.exclude_cameras if c not in keys)
        src = replace(src, cameras=keys, exclude_cameras=kept)
        convert([src], uni, workers=workers)
    else:
        print(f"{uni} is complete; kept")
    times["convert"] = time.perf_counter() - t
    _stage("3. sampling diagnostics")
    ds = UniActDataset(uni, cameras=())
    for path in write_report(
        FrameIndex.from_dataset(ds), list(ds.meta["embodiments"]), out / "sampling"
    ).values():
        print(path)
    inputs = "privileged state" if state else "image"
    _stage(f"4. train the small AML policy ({inputs} + proprioception + instruction)")
    t = time.perf_counter()
    demo = RECIPES["demo"]
    cfg = replace(demo, out=str(out / "train"), seed=seed, data=replace(demo.data, path=str(uni)))
    if state:
        # The goal is in the native state: no shortcut to break, and runs before had none.
        cfg = replace(
            cfg,
            data=replace(cfg.data, cameras=(), native_state=True),
            policy=replace(cfg.policy, state_dropout=0.0),
        )
    cfg = override(cfg, overrides or [])
    ckpt = train(cfg)
    times["train"] = time.perf_counter() - t
    print(f"checkpoint: {ckpt}")
    _stage("5. evaluate")
    t = time.perf_counter()
    mae = validation_mae(ckpt)
    print("validation MAE on held-out episodes (unified units):")
    print(mae_table(mae))
    summary = closed_loop(
        ckpt,
        "metaworld",
        tuple(tasks),
        eval_episodes,
        out / "eval",
        seed=seed,
        videos=0 if state else 1,
        workers=workers,
        progress=False,
    )
    times["evaluate"] = time.perf_counter() - t
    _stage("6. plots and summary")
    loss_png = plot_losses(Path(cfg.out) / "metrics.jsonl", out)
    result: dict[str, Any] = {
        "closed_loop": summary,
        "validation_mae": mae,
        "checkpoint": str(ckpt),
        "seconds": {**times, "total": time.perf_counter() - t0},
        "config": cfg.__dict__,
    }
    (out / "demo_summary.json").write_text(json.dumps(result, indent=1, default=str))
    gifs = "" if state else f", {out / 'eval' / 'videos'}/*.gif"
    print(f"plots: {loss_png}, {out / 'sampling'}/*.png{gifs}")
    print(
        f"\nclosed-loop success ({eval_episodes} evaluation episodes per task, "
        "seeds disjoint from the recorded ones):"
    )
    print(table(summary))
    secs = ", ".join(f"{k} {v / 60:.1f} min" for k, v in result["seconds"].items())
    print(f"\ntime: {secs}")
    return 0
