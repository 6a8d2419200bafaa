"""``abot eval``: a checkpoint's validation MAE (unified units, on its run's held-out episodes)
and its closed-loop success through the simulation harness."""

from __future__ import annotations

import functools
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch


def checkpoint_config(checkpoint: str | Path) -> tuple[Path, Any]:
    """The checkpoint folder and the :class:`TrainConfig` of the run that wrote it."""
    from abot.policy.checkpoint import latest_checkpoint
    from abot.policy.config import TrainConfig

    path = latest_checkpoint(checkpoint)
    if path is None:
        raise FileNotFoundError(f"{checkpoint}: no checkpoint (state.json) there")
    saved = json.loads((path / "state.json").read_text())["train"]
    return path, TrainConfig.from_dict(saved, str(path / "state.json"))


def validation_mae(checkpoint: str | Path, steps: int | None = None) -> dict[str, Any]:
    """Validation MAE of the checkpoint (EMA weights if any) on its run's held-out episodes."""
    from abot.policy.data import Data
    from abot.policy.inference import TrainedPolicy
    from abot.policy.validation import validate

    path, cfg = checkpoint_config(checkpoint)
    if not Path(cfg.data).is_dir():
        raise FileNotFoundError(f"{path}: its training data {cfg.data} is not there")
    cfg = replace(cfg, steps=steps or cfg.steps)
    data = Data(cfg, 0, 1)
    policy = TrainedPolicy(path, steps=cfg.steps)
    return validate(policy.model, data, cfg, torch.device("cpu"))


def closed_loop(
    checkpoint: str | Path,
    suite: str,
    tasks: tuple[str, ...] | None,
    episodes: int,
    out: str | Path,
    *,
    steps: int | None = None,
    execute: int = 8,
    seed: int = 0,
    videos: int = 0,
    workers: int | None = None,
    time_limit: float = 300.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Success rates of the checkpoint on ``suite`` (the harness's summary)."""
    from abot.policy.inference import TrainedPolicy, policy_factory
    from abot.sim.evaluate import EvalConfig, evaluate
    from abot.sim.suites import get_suite

    probe = TrainedPolicy(checkpoint, steps=steps, execute=execute, seed=seed)
    s = get_suite(suite)
    cfg = EvalConfig(
        suite=suite,
        tasks=tuple(tasks or s.default_tasks),
        episodes=episodes,
        seed=seed,
        execute=1,  # the policy re-plans itself every `execute` steps
        time_limit=time_limit,
        cameras=probe.sim_cameras,
        size=probe.cfg.image_size or 128,
        videos=videos,
    )
    factory = functools.partial(
        policy_factory, str(probe.path), steps=steps, execute=execute, seed=seed
    )
    return evaluate(cfg, factory, out, workers=workers, progress=progress)


def mae_table(v: dict[str, Any]) -> str:
    """Validation MAE as a plain-text table."""
    if not v:
        return "(no validation episodes: every task has a single episode)"
    rows: list[tuple[str, ...]] = [("group", "MAE", "pos (m)", "rot (rad)", "gripper")]
    groups = [("overall", v["overall"])]
    groups += [(f"dataset {k}", b) for k, b in v.get("datasets", {}).items()]
    groups += [(f"embodiment {k}", b) for k, b in v.get("embodiments", {}).items()]
    for name, b in groups:
        rows.append((name, *(f"{b[k]:.4f}" for k in ("mae", "mae_pos", "mae_rot", "mae_grip"))))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)) for r in rows)
