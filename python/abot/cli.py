"""The ``abot`` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path


def _cleaning(pairs: list[str]) -> object:
    from abot.data.cleaning import CleaningConfig

    kinds = {f.name: f.type for f in fields(CleaningConfig)}
    values: dict[str, object] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or key not in kinds or key == "languages":
            raise ValueError(
                f"--clean {pair!r}: expected KEY=VALUE with KEY one of "
                f"{sorted(k for k in kinds if k != 'languages')}"
            )
        try:
            values[key] = int(raw) if kinds[key] == "int" else float(raw)
        except ValueError:
            raise ValueError(f"--clean {pair!r}: {raw!r} is not a number") from None
    return CleaningConfig(**values)  # type: ignore[arg-type]


def _convert(args: argparse.Namespace) -> int:
    from abot.data.convert import convert
    from abot.data.source import parse_source

    sources = [parse_source(s) for s in args.sources]
    convert(sources, args.out, cleaning=_cleaning(args.clean), workers=args.workers)  # type: ignore[arg-type]
    return 0


def _sampling_report(args: argparse.Namespace) -> int:
    from abot.data.loader import UniActDataset
    from abot.data.sampling import FrameIndex
    from abot.data.sampling_report import write_report

    ds = UniActDataset(args.dataset, cameras=())
    files = write_report(
        FrameIndex.from_dataset(ds),
        list(ds.meta["embodiments"]),
        Path(args.out),
        single_arm_share=args.single_arm_share,
        budget=args.budget,
    )
    for path in files.values():
        print(path)
    return 0


def _sim_record(args: argparse.Namespace) -> int:
    from abot.sim.record import record

    record(
        args.suite,
        args.tasks,
        args.episodes,
        args.out,
        cameras=args.cameras,
        size=args.size,
        seed=args.seed,
        keep_failures=args.keep_failures,
        workers=args.workers,
    )
    return 0


def _policy_factory(spec: str, suite: str, through_unified: bool) -> object:
    import functools

    from abot.sim import evaluate as ev

    if spec == "expert":
        base: object = ev.Expert
    elif spec.startswith("replay:"):
        base = functools.partial(ev.Replay.from_dataset, spec.removeprefix("replay:"))
    else:
        raise ValueError(
            f"--policy {spec!r}: this build evaluates 'expert' and 'replay:DATASET'; trained "
            "checkpoints need the AML policy package (abot.policy), which is not here yet"
        )
    if not through_unified:
        return base
    from abot.data.source import Source
    from abot.sim.suites import get_suite

    spec_ = Source.from_preset(get_suite(suite).preset, ".").spec
    return functools.partial(ev.unified_wrapper, base, spec_)


def _sim_eval(args: argparse.Namespace) -> int:
    from abot.sim.evaluate import EvalConfig, evaluate
    from abot.sim.suites import EVAL, RECORD, get_suite

    suite = get_suite(args.suite)
    cfg = EvalConfig(
        suite=args.suite,
        tasks=tuple(args.tasks or suite.default_tasks),
        episodes=args.episodes,
        seed=args.seed,
        execute=args.execute,
        time_limit=args.time_limit,
        size=args.size,
        videos=args.videos,
        purpose=RECORD if args.policy.startswith("replay:") else EVAL,
    )
    factory = _policy_factory(args.policy, args.suite, args.through_unified)
    evaluate(cfg, factory, args.out, workers=args.workers)  # type: ignore[arg-type]
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``abot``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="abot", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo",
        help="convert a real arm's joint trajectory to end-effector deltas, checked against "
        "Pinocchio",
    )
    demo.add_argument("--arm", default="panda", help="panda, ur5, so101 or kinova")
    demo.add_argument("--steps", type=int, default=2000, help="trajectory length")
    demo.add_argument("--seed", type=int, default=0)
    conv = sub.add_parser(
        "convert", help="LeRobot v3.0 sources -> one cleaned UniACT dataset (LeRobot v3.0)"
    )
    conv.add_argument(
        "sources",
        nargs="+",
        metavar="SRC",
        help="PRESET:ROOT (presets: libero, aloha) or a source .toml",
    )
    conv.add_argument("--out", required=True, help="output folder (must not exist)")
    conv.add_argument("--workers", type=int, default=None, help="staging processes (default: CPUs)")
    conv.add_argument(
        "--clean",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a cleaning threshold (see abot.data.cleaning.CleaningConfig)",
    )
    rep = sub.add_parser("sampling-report", help="sampling diagnostics of a UniACT mix as PNGs")
    rep.add_argument("dataset", help="a UniACT dataset folder")
    rep.add_argument("--out", required=True, help="folder for the PNG files")
    rep.add_argument("--single-arm-share", type=float, default=0.5)
    rep.add_argument("--budget", type=int, default=10_000, help="largest T of Coverage@T")
    sim = sub.add_parser("sim", help="simulated sources and closed-loop evaluation")
    simsub = sim.add_subparsers(dest="sim_command", required=True)
    rec = simsub.add_parser("record", help="scripted experts -> a LeRobot v3.0 dataset")
    rec.add_argument("--suite", required=True, choices=["metaworld", "aloha"])
    rec.add_argument("--tasks", nargs="*", help="default: MetaWorld's MT10 / both ALOHA tasks")
    rec.add_argument("--episodes", type=int, default=10, help="per task")
    rec.add_argument("--cameras", nargs="*", help="default: the suite's first (corner / top)")
    rec.add_argument("--size", type=int, default=128)
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--out", required=True)
    rec.add_argument("--keep-failures", action="store_true", help="also write failed episodes")
    rec.add_argument("--workers", type=int, default=None)
    ev = simsub.add_parser("eval", help="closed-loop success rates of a policy")
    ev.add_argument("--policy", required=True, help="expert or replay:DATASET")
    ev.add_argument("--suite", required=True, choices=["metaworld", "aloha"])
    ev.add_argument("--tasks", nargs="*")
    ev.add_argument("--episodes", type=int, default=10, help="per task")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--execute", type=int, default=8, help="actions run per chunk (k)")
    ev.add_argument("--time-limit", type=float, default=300.0, help="seconds per episode")
    ev.add_argument("--size", type=int, default=128)
    ev.add_argument("--videos", type=int, default=0, help="GIFs of the first N episodes per task")
    ev.add_argument(
        "--through-unified",
        action="store_true",
        help="route actions through to_unified -> from_unified",
    )
    ev.add_argument("--out", required=True, help="results folder (resumed if it exists)")
    ev.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    try:
        if args.command == "demo":
            from abot.demo import run

            return run(arm=args.arm, steps=args.steps, seed=args.seed)
        if args.command == "convert":
            return _convert(args)
        if args.command == "sampling-report":
            return _sampling_report(args)
        if args.command == "sim":
            return _sim_record(args) if args.sim_command == "record" else _sim_eval(args)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"abot: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        hint = " (pip install pin==4.1.0)" if e.name == "pinocchio" else ""
        print(f"abot: error: {e}{hint}", file=sys.stderr)
        return 2
    return 2
