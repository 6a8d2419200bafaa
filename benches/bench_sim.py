"""Simulation throughput: env steps/s of the scripted experts while recording (without and with
one 128x128 camera: MetaWorld's corner, ALOHA's top, LIBERO's agentview), and of closed-loop
evaluation with a policy in the loop (the expert routed through to_unified -> from_unified), one
process each.

    .venv/bin/python benches/bench_sim.py
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


from abot.data.source import Source
from abot.sim import evaluate as ev
from abot.sim.render import Renderer
from abot.sim.suites import get_suite


def expert_steps_per_s(suite_name: str, task: str, episodes: int, size: int | None) -> float:
    """Stepping (and rendering) only; building the env is timed apart (see ``build_seconds``)."""
    suite = get_suite(suite_name)
    steps, spent = 0, 0.0
    for i in range(episodes):
        env = suite.make(task, 1000 + i)
        state = env.reset()
        expert = env.expert()
        renderer = Renderer(suite.physics(env)[0], size) if size else None
        t0 = time.perf_counter()
        for _ in range(env.max_steps):
            if renderer is not None:
                renderer.render(suite.physics(env)[1], suite.cameras[0])
            state, ok = env.step(expert(state))
            steps += 1
            if ok:
                break
        spent += time.perf_counter() - t0
        if renderer is not None:
            renderer.close()
    return steps / spent


def build_seconds(suite_name: str, task: str, n: int = 3) -> float:
    from abot.sim import libero_suite

    suite = get_suite(suite_name)
    t0 = time.perf_counter()
    for i in range(n):
        libero_suite._ENV.clear()  # LIBERO keeps its env for the next episode; time a build
        suite.make(task, i).reset()
    return (time.perf_counter() - t0) / n


def eval_steps_per_s(suite_name: str, task: str, episodes: int) -> float:
    suite = get_suite(suite_name)
    spec = Source.from_preset(suite.preset, ".").spec
    cfg = ev.EvalConfig(suite_name, (task,), 1, execute=1)
    steps, t0 = 0, time.perf_counter()
    for i in range(episodes):
        r = ev.run_episode(cfg, lambda: ev.ThroughUnified(ev.Expert(), spec), task, i, None)
        steps += r["steps"]
    return steps / (time.perf_counter() - t0)


def main() -> None:
    rows = []
    for suite, task, n in (
        ("metaworld", "push-v3", 10),
        ("aloha", "transfer-cube", 3),
        ("libero", "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket", 3),
    ):
        bare = expert_steps_per_s(suite, task, n, None)
        cam = expert_steps_per_s(suite, task, n, 128)
        loop = eval_steps_per_s(suite, task, n)
        rows.append((suite, task, bare, cam, loop, build_seconds(suite, task)))
    print(
        "| suite | task | expert, no rendering | expert + one 128x128 camera | eval loop "
        "(expert via unified, incl. env build) | env build + reset (s) |"
    )
    print("|---|---|---|---|---|---|")
    for suite, task, bare, cam, loop, build in rows:
        print(f"| {suite} | {task} | {bare:,.0f} | {cam:,.0f} | {loop:,.0f} | {build:.2f} |")


if __name__ == "__main__":
    main()
