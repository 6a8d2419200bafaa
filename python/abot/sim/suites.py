"""The registry of simulated suites and what recording and evaluation need from them.

A suite makes environments (``make(task, seed)``) exposing ``reset() -> state``,
``step(action) -> (state, success)``, ``expert()``, ``instruction``, ``max_steps`` and the MuJoCo
model/data for rendering; it names its tasks, cameras, fps and the action-spec preset that maps
it into UniACT. Episode seeds come from one :class:`numpy.random.SeedSequence` per purpose, so
recording and evaluation seeds never meet.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Any

import numpy as np

RECORD, EVAL = 0, 1  # seed purposes


@dataclass(frozen=True)
class Suite:
    """One simulator family."""

    name: str
    fps: int
    tasks: tuple[str, ...]
    default_tasks: tuple[str, ...]
    cameras: tuple[str, ...]
    preset: str  # the source preset in abot/data/presets
    state_dim: int
    action_dim: int
    make: Callable[..., Any]  # (task, seed) -> env; with init_states also (task, seed, index)
    physics: Callable[[Any], tuple[Any, Any]]  # env -> (mujoco model, data)
    # Action dims that recording noise perturbs (``record(noise=...)``): relative motions a
    # state-feedback expert corrects; none where the expert does not relabel perturbed states.
    noise_dims: tuple[int, ...] = ()
    # Dataset key of each camera where it differs (``observation.images.<key>``).
    camera_keys: dict[str, str] = field(default_factory=dict)
    # Evaluation episode i starts from the task's shipped init state i: ``make(task, seed, i)``.
    init_states: bool = False

    def camera(self, key: str) -> str:
        """The simulator camera recorded under dataset key ``key``."""
        return next((c for c, k in self.camera_keys.items() if k == key), key)


def _metaworld() -> Suite:
    from abot.sim import metaworld_suite as mw

    return Suite(
        name="metaworld",
        fps=mw.FPS,
        tasks=tuple(mw.INSTRUCTIONS),
        default_tasks=mw.TRAIN_TASKS,
        cameras=mw.CAMERAS,
        preset="metaworld",
        state_dim=39,
        action_dim=4,
        make=mw.MetaWorldEnv,
        physics=lambda env: env.physics,
        noise_dims=(0, 1, 2),
    )


def _aloha() -> Suite:
    from abot.sim import aloha_suite as al

    return Suite(
        name="aloha",
        fps=al.FPS,
        tasks=al.TASKS,
        default_tasks=al.TASKS,
        cameras=al.CAMERAS,
        preset="aloha_ee",
        state_dim=16,
        action_dim=16,
        make=al.AlohaEnv,
        physics=lambda env: (env.physics.model.ptr, env.physics.data.ptr),
    )


def _libero() -> Suite:
    from abot.sim import libero_suite as lb

    lb.require()
    return Suite(
        name="libero",
        fps=lb.FPS,
        tasks=lb.task_names(),
        default_tasks=lb.SCRIPTED,
        cameras=lb.CAMERAS,
        preset="libero",
        state_dim=8,
        action_dim=7,
        make=lb.LiberoEnv,
        physics=lambda env: env.physics,
        noise_dims=(0, 1, 2),
        camera_keys=lb.CAMERA_KEYS,
        init_states=True,
    )


SUITES: dict[str, Callable[[], Suite]] = {
    "metaworld": _metaworld,
    "aloha": _aloha,
    "libero": _libero,
}


def get_suite(name: str) -> Suite:
    """The suite called ``name`` (``metaworld``, ``aloha`` or ``libero``)."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; suites: {', '.join(SUITES)}")
    return SUITES[name]()


def episode_seed(seed: int, purpose: int, task: str, episode: int) -> int:
    """The env seed of one episode: distinct streams per (seed, purpose, task)."""
    task_key = int.from_bytes(task.encode()[:16].ljust(16, b"\0"), "little")
    ss = np.random.SeedSequence([seed, purpose, task_key, episode])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def run_parallel(
    fn: Callable[[Any], Any], jobs: list[Any], workers: int | None, progress: bool
) -> Iterator[Any]:
    """``fn`` over ``jobs`` in spawned processes (in order), or here for one worker or job;
    a progress bar of episodes when asked."""
    workers = workers or os.cpu_count() or 1
    pool = None
    it: Any
    if workers <= 1 or len(jobs) <= 1:
        it = map(fn, jobs)
    else:
        pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
        it = pool.map(fn, jobs)
    try:
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=len(jobs), desc="episodes", unit="ep", file=sys.stderr)
        yield from it
    finally:
        if pool is not None:
            pool.shutdown()
