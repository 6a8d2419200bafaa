"""``abot sim record``: scripted experts → a LeRobot v3.0 dataset written by lerobot's writer.

Episodes run in parallel processes (each returns its whole episode), and are written in
(task, episode) order, so the bytes depend on the seed only. Per frame: the native
``observation.state`` and ``action``, the chosen camera images, ``next.success``, and the task's
instruction; ``meta/abot_sim.json`` records each episode's env seed, success and length, and how
many failed expert episodes were left out.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from abot.keys import META_SIM
from abot.sim.render import check_rendering
from abot.sim.suites import RECORD, episode_seed, get_suite, run_parallel

# Steps recorded after the task first succeeds, so a policy also learns to finish calmly.
AFTER_SUCCESS = 10


@dataclass(frozen=True)
class Episode:
    """One expert rollout."""

    task: str
    index: int
    seed: int
    states: np.ndarray  # (T, state_dim)
    actions: np.ndarray  # (T, action_dim)
    success: np.ndarray  # (T,) bool: solved at or before this step
    images: dict[str, np.ndarray]  # camera -> (T, size, size, 3) uint8
    instruction: str

    @property
    def solved(self) -> bool:
        return bool(len(self.success) and self.success[-1])


def rollout(
    suite_name: str,
    task: str,
    index: int,
    seed: int,
    cameras: Sequence[str],
    size: int,
    noise: float = 0.0,
) -> Episode:
    """Runs the suite's expert on one seeded episode until success (+ a few steps) or the step
    limit, rendering ``cameras`` at every step.

    With ``noise`` > 0 the env executes the expert's action plus Gaussian noise of that std on
    the suite's ``noise_dims`` (drawn from the episode seed), while the episode records the
    expert's own action: the data then shows states off the expert's path labelled with how the
    expert gets back (DART, Laskey et al. 2017)."""
    from abot.sim.render import Renderer

    suite = get_suite(suite_name)
    env = suite.make(task, seed)
    state = env.reset()
    expert = env.expert()
    dims = list(suite.noise_dims)
    rng = np.random.default_rng([seed, 1])  # not the env's own stream, seeded with seed alone
    renderer = Renderer(suite.physics(env)[0], size) if cameras else None
    states, actions, success = [], [], []
    frames: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    done_at = None
    for t in range(env.max_steps):
        if renderer is not None:
            data = suite.physics(env)[1]
            for c in cameras:
                frames[c].append(renderer.render(data, c))
        action = np.asarray(expert(state), dtype=np.float64)
        executed = action
        if noise:
            executed = action.copy()
            executed[dims] += rng.normal(0.0, noise, len(dims))
        try:
            next_state, ok = env.step(executed)
        except Exception:  # a diverging simulation ends the episode as a failure
            break
        states.append(state)
        actions.append(action)
        state = next_state
        if ok and done_at is None:
            done_at = t
        success.append(done_at is not None)
        if done_at is not None and t >= done_at + AFTER_SUCCESS:
            break
    if renderer is not None:
        renderer.close()
    frames = {c: v[: len(actions)] for c, v in frames.items()}
    return Episode(
        task,
        index,
        seed,
        np.array(states),
        np.array(actions),
        np.array(success),
        {c: np.array(v) for c, v in frames.items()},
        env.instruction,
    )


def _rollout(args: tuple[Any, ...]) -> Episode:
    return rollout(*args)


def record(
    suite_name: str,
    tasks: Sequence[str] | None,
    episodes: int,
    out: str | Path,
    *,
    cameras: Sequence[str] | None = None,
    size: int = 128,
    seed: int = 0,
    keep_failures: bool = False,
    noise: float = 0.0,
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Records ``episodes`` expert episodes of each task into a new dataset at ``out``;
    ``noise`` perturbs the executed actions, not the recorded ones (see :func:`rollout`).

    Returns the summary stored in ``meta/abot_sim.json``.

    Raises:
        ValueError: unknown suite, tasks or cameras; ``out`` exists; nothing succeeded.
        RuntimeError: offscreen rendering is unavailable (the message says what to install).
    """
    suite = get_suite(suite_name)
    tasks = list(tasks or suite.default_tasks)
    bad = [t for t in tasks if t not in suite.tasks]
    if bad:
        raise ValueError(f"unknown {suite.name} tasks {bad}; e.g. {', '.join(suite.tasks[:4])}")
    cameras = list(cameras if cameras is not None else suite.cameras[:1])
    bad = [c for c in cameras if c not in suite.cameras]
    if bad:
        raise ValueError(f"unknown {suite.name} cameras {bad}; cameras: {', '.join(suite.cameras)}")
    if episodes < 1 or size < 8:
        raise ValueError(f"need episodes >= 1 and size >= 8, got {episodes} and {size}")
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite std >= 0, got {noise}")
    if noise and not suite.noise_dims:
        raise ValueError(
            f"noise: the {suite.name} experts do not relabel perturbed states; "
            "record it with noise 0"
        )
    out = Path(out)
    if out.exists():
        raise ValueError(f"{out} already exists; choose another --out or remove it")
    check_rendering()
    jobs = [
        (suite.name, t, i, episode_seed(seed, RECORD, t, i), cameras, size, noise)
        for t in tasks
        for i in range(episodes)
    ]
    t0 = time.perf_counter()
    results = list(run_parallel(_rollout, jobs, workers, progress))
    seconds = time.perf_counter() - t0
    kept = [e for e in results if (keep_failures and len(e.actions)) or e.solved]
    if not kept:
        raise ValueError("no expert episode succeeded; nothing to write")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    _write(tmp, suite, kept, cameras, size)
    summary: dict[str, Any] = {
        "suite": suite.name,
        "seed": seed,
        "size": size,
        "cameras": cameras,
        "noise": noise,
        "episodes": [
            {
                "task": e.task,
                "index": e.index,
                "seed": e.seed,
                "success": e.solved,
                "length": len(e.actions),
            }
            for e in kept
        ],
        "per_task": {
            t: {
                "attempted": sum(e.task == t for e in results),
                "succeeded": sum(e.task == t and e.solved for e in results),
            }
            for t in tasks
        },
        "failed_left_out": len(results) - len(kept),
        "env_steps": int(sum(len(e.actions) for e in results)),
        "seconds": seconds,
    }
    (tmp / META_SIM).write_text(json.dumps(summary, indent=1))
    os.replace(tmp, out)
    if progress:
        for t, c in summary["per_task"].items():
            print(f"{t:32} {c['succeeded']}/{c['attempted']} expert successes")
        print(
            f"wrote {out}: {len(kept)} episodes, {summary['failed_left_out']} failed ones left "
            f"out; {summary['env_steps'] / seconds:.0f} env steps/s",
            file=sys.stderr,
        )
    return summary


def _write(root: Path, suite: Any, episodes: list[Episode], cameras: list[str], size: int) -> None:
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from abot.data.lerobot_io import quiet_writer

    datasets.disable_progress_bars()
    keys = {c: f"observation.images.{suite.camera_keys.get(c, c)}" for c in cameras}
    features: dict[str, Any] = {
        "observation.state": {"dtype": "float64", "shape": (suite.state_dim,), "names": None},
        "action": {"dtype": "float64", "shape": (suite.action_dim,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    for c in cameras:
        features[keys[c]] = {
            "dtype": "image",
            "shape": (size, size, 3),
            "names": ["height", "width", "channel"],
        }
    ds = LeRobotDataset.create(
        repo_id=f"abot/{root.name.removesuffix('.partial')}",
        fps=suite.fps,
        features=features,
        root=root,
        use_videos=False,
        robot_type=suite.name,
        image_writer_threads=4 if cameras else 0,
    )
    for e in episodes:
        for t in range(len(e.actions)):
            frame: dict[str, Any] = {
                "observation.state": e.states[t],
                "action": e.actions[t],
                "next.success": np.array([e.success[t]]),
                "task": e.instruction,
            }
            for c in cameras:
                frame[keys[c]] = e.images[c][t]
            ds.add_frame(frame)
        with quiet_writer():
            ds.save_episode()
    ds.finalize()
