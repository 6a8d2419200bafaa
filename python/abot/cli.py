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
    args = parser.parse_args(argv)
    try:
        if args.command == "demo":
            from abot.demo import run

            return run(arm=args.arm, steps=args.steps, seed=args.seed)
        if args.command == "convert":
            return _convert(args)
        if args.command == "sampling-report":
            return _sampling_report(args)
    except (FileNotFoundError, ValueError) as e:
        print(f"abot: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        hint = " (pip install pin==4.1.0)" if e.name == "pinocchio" else ""
        print(f"abot: error: {e}{hint}", file=sys.stderr)
        return 2
    return 2
