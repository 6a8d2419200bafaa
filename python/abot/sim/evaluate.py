"""Closed-loop evaluation: a policy drives a simulated suite and the simulator says whether the
task succeeded.

The loop: observation → ``policy.act`` → a chunk of native actions → the first ``k`` go to the
env (receding horizon) → re-plan. A policy is anything with ``reset(task, instruction, seed)``
and ``act(observation) -> (K, action_dim)`` native actions. The scripted expert, a replay of
recorded actions and the trained AML policy (:func:`closed_loop` from a checkpoint) all fit;
:class:`ThroughUnified` routes any policy's
actions through ``to_unified`` → ``from_unified``.

Episodes run in worker processes; each result is appended to ``results.jsonl`` as it finishes,
and a rerun skips what is there. A policy that raises or returns non-finite actions fails its
episode with the reason instead of ending the run; so does the per-episode time limit.
"""

from __future__ import annotations

import functools
import json
import math
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from abot.sim.render import check_rendering
from abot.sim.suites import EVAL, episode_seed, get_suite, run_parallel

RESULTS = "results.jsonl"


class Policy(Protocol):
    """What the harness drives."""

    def reset(self, task: str, instruction: str, seed: int) -> None: ...

    def act(self, observation: dict[str, Any]) -> np.ndarray: ...


class Expert:
    """The suite's scripted expert, one action per call (needs the live env: the harness
    passes it as ``observation["env"]``)."""

    def reset(self, task: str, instruction: str, seed: int) -> None:
        self._fn: Callable[[np.ndarray], np.ndarray] | None = None

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        if self._fn is None:
            self._fn = observation["env"].expert()
        return np.asarray(self._fn(observation["state"]), dtype=np.float64)[None]


class Replay:
    """Plays back recorded native actions: ``episodes`` maps (task, env seed) to (T, A)."""

    def __init__(self, episodes: dict[tuple[str, int], np.ndarray]) -> None:
        self.episodes = episodes

    @staticmethod
    def from_dataset(root: str | Path) -> Replay:
        """The actions of a dataset written by ``abot sim record``."""
        from abot.data.lerobot_io import fixed_list, read_columns
        from abot.keys import META_SIM

        meta = json.loads((Path(root) / META_SIM).read_text())
        table = read_columns(Path(root), ["action", "episode_index"])
        actions = fixed_list(table, "action")
        ep = table["episode_index"].to_numpy()
        return Replay(
            {(e["task"], e["seed"]): actions[ep == i] for i, e in enumerate(meta["episodes"])}
        )

    def reset(self, task: str, instruction: str, seed: int) -> None:
        self._actions = self.episodes[task, seed]
        self._t = 0

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        a = self._actions[min(self._t, len(self._actions) - 1)]
        self._t += 1
        return a[None]


class ThroughUnified:
    """Wraps a policy: every native action goes to the unified space and back, given the state
    it is taken in (no learning; checks that the conversion keeps the policy working)."""

    def __init__(self, inner: Policy, spec: Any) -> None:
        self.inner, self.spec = inner, spec

    def reset(self, task: str, instruction: str, seed: int) -> None:
        self.inner.reset(task, instruction, seed)

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        from abot_core.codec import from_unified, to_unified

        actions = self.inner.act(observation)
        states = np.repeat(observation["state"][None], len(actions), axis=0)
        unified, _ = to_unified(actions, states, self.spec)
        return from_unified(unified, states, self.spec)


def unified_wrapper(make_inner: Callable[[], Policy], spec: Any) -> ThroughUnified:
    """``ThroughUnified(make_inner(), spec)``: a picklable policy factory for the workers."""
    return ThroughUnified(make_inner(), spec)


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation."""

    suite: str
    tasks: tuple[str, ...]
    episodes: int
    seed: int = 0
    execute: int = 8  # actions executed per chunk before re-planning
    time_limit: float = 300.0  # wall-clock seconds per episode
    cameras: tuple[str, ...] = ()  # image keys the policy reads (the dataset's camera names)
    size: int = 128
    videos: int = 0  # GIFs of the first rollouts per task
    # Evaluation seeds come from their own stream, disjoint from recording; replaying a
    # recording on purpose uses the recording's (suites.RECORD).
    purpose: int = EVAL

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.execute < 1 or self.time_limit <= 0:
            raise ValueError(
                f"need episodes >= 1, execute >= 1, time_limit > 0; got {self.episodes}, "
                f"{self.execute}, {self.time_limit}"
            )


def run_episode(
    cfg: EvalConfig, make_policy: Callable[[], Policy], task: str, index: int, out: Path | None
) -> dict[str, Any]:
    """One closed-loop episode; never raises for policy faults (they fail the episode)."""
    from abot.sim.render import Renderer

    suite = get_suite(cfg.suite)
    seed = episode_seed(cfg.seed, cfg.purpose, task, index)
    # A replay needs the recorded scene; evaluation starts from the shipped init states.
    shipped = suite.init_states and cfg.purpose == EVAL
    env = suite.make(task, seed, index) if shipped else suite.make(task, seed)
    state = env.reset()
    record_video = out is not None and index < cfg.videos
    first = suite.camera_keys.get(suite.cameras[0], suite.cameras[0])
    cams = list(cfg.cameras) or ([first] if record_video else [])
    renderer = Renderer(suite.physics(env)[0], cfg.size) if cams else None
    frames: list[np.ndarray] = []
    result: dict[str, Any] = {"task": task, "episode": index, "seed": seed}
    t0 = time.perf_counter()
    steps, success, reason = 0, False, ""
    policy: Policy | None = None
    try:
        policy = make_policy()
        policy.reset(task, env.instruction, seed)
        while steps < env.max_steps and not success:
            if time.perf_counter() - t0 > cfg.time_limit:
                reason = f"time limit of {cfg.time_limit:g} s"
                break
            obs: dict[str, Any] = {"state": state, "instruction": env.instruction, "env": env}
            if renderer is not None:
                data = suite.physics(env)[1]
                obs["images"] = {c: renderer.render(data, suite.camera(c)) for c in cams}
                if record_video:
                    frames.append(obs["images"][cams[0]])
            try:
                chunk = np.asarray(policy.act(obs), dtype=np.float64)
            except Exception as e:  # a policy bug fails this episode, not the run
                reason = f"policy raised {type(e).__name__}: {e}"
                break
            if chunk.ndim != 2 or chunk.shape[1] != suite.action_dim or len(chunk) == 0:
                reason = f"policy returned shape {chunk.shape}, expected (K, {suite.action_dim})"
                break
            if not np.isfinite(chunk).all():
                reason = "policy returned non-finite actions"
                break
            for a in chunk[: cfg.execute]:
                state, success = env.step(a)
                steps += 1
                if success or steps >= env.max_steps:
                    break
    except Exception as e:  # env failures are reported the same way
        reason = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=3)}"
    finally:
        if renderer is not None:
            renderer.close()
        close = getattr(policy, "close", None)  # a remote policy's connection
        if callable(close):
            close()
    if not success and not reason:
        reason = f"not solved in {env.max_steps} steps"
    result.update(
        success=bool(success),
        steps=steps,
        reason="" if success else reason,
        seconds=time.perf_counter() - t0,
    )
    if record_video and frames and out is not None:
        from PIL import Image

        path = out / "videos" / f"{task}_{index:03d}.gif"
        path.parent.mkdir(parents=True, exist_ok=True)
        imgs = [Image.fromarray(f) for f in frames[::2]]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=1000 // 25, loop=0)
        result["video"] = str(path)
    return result


def _job(args: tuple[EvalConfig, Callable[[], Policy], str, int, Path]) -> dict[str, Any]:
    return run_episode(*args)


def evaluate(
    cfg: EvalConfig,
    make_policy: Callable[[], Policy],
    out: str | Path,
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs (or resumes) an evaluation into ``out``; returns the summary (also ``summary.json``).

    ``make_policy`` must be picklable (a module-level function or class) when ``workers`` > 1.
    """
    suite = get_suite(cfg.suite)
    bad = [t for t in cfg.tasks if t not in suite.tasks]
    if bad:
        raise ValueError(f"unknown {suite.name} tasks {bad}")
    check_rendering()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results_file = out / RESULTS
    done = {}
    if results_file.is_file():
        for line in results_file.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                done[r["task"], r["episode"]] = r
    jobs = [
        (cfg, make_policy, t, i, out)
        for t in cfg.tasks
        for i in range(cfg.episodes)
        if (t, i) not in done
    ]
    with results_file.open("a") as f:
        for r in run_parallel(_job, jobs, workers, progress):
            f.write(json.dumps(r) + "\n")
            f.flush()
            done[r["task"], r["episode"]] = r
    summary = summarise([done[t, i] for t in cfg.tasks for i in range(cfg.episodes)])
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if progress:
        print(table(summary))
    return summary


def wilson(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def summarise(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success rate with its 95 % Wilson interval and mean steps to success, per task and
    overall; failure reasons counted."""

    def block(rs: Sequence[dict[str, Any]]) -> dict[str, Any]:
        k = sum(r["success"] for r in rs)
        lo, hi = wilson(k, len(rs))
        steps = [r["steps"] for r in rs if r["success"]]
        reasons: dict[str, int] = {}
        for r in rs:
            if not r["success"]:
                key = r["reason"].split("\n")[0][:80]
                reasons[key] = reasons.get(key, 0) + 1
        return {
            "episodes": len(rs),
            "successes": k,
            "rate": k / max(len(rs), 1),
            "ci95": [lo, hi],
            "mean_steps_to_success": float(np.mean(steps)) if steps else None,
            "failures": reasons,
        }

    tasks = sorted({r["task"] for r in results})
    return {
        "tasks": {t: block([r for r in results if r["task"] == t]) for t in tasks},
        "overall": block(results),
    }


def table(summary: dict[str, Any]) -> str:
    """The summary as a plain-text table."""
    rows = [("task", "success", "rate", "95% CI", "steps")]
    for name, b in [*summary["tasks"].items(), ("overall", summary["overall"])]:
        steps = b["mean_steps_to_success"]
        rows.append(
            (
                name,
                f"{b['successes']}/{b['episodes']}",
                f"{b['rate']:.2f}",
                f"[{b['ci95'][0]:.2f}, {b['ci95'][1]:.2f}]",
                "-" if steps is None else f"{steps:.0f}",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in rows)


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
    """Success rates of a trained checkpoint on ``suite`` (:func:`evaluate`'s summary)."""
    from abot.policy.inference import TrainedPolicy, policy_factory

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
