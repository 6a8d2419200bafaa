"""The ``abot`` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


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
    args = parser.parse_args(argv)
    try:
        if args.command == "demo":
            from abot.demo import run

            return run(arm=args.arm, steps=args.steps, seed=args.seed)
    except FileNotFoundError as e:
        print(f"abot: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        hint = " (pip install pin==4.1.0)" if e.name == "pinocchio" else ""
        print(f"abot: error: {e}{hint}", file=sys.stderr)
        return 2
    return 2
