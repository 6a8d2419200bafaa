"""The ``abot`` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

if TYPE_CHECKING:
    from typing import Unpack

    from abot.data.cleaning import CleaningConfig
    from abot.sim.evaluate import Policy


def _cleaning(pairs: list[str]) -> CleaningConfig:
    from abot.data.cleaning import CleaningConfig
    from abot.policy.config import override

    cfg: CleaningConfig = override(CleaningConfig(), pairs)
    return cfg


def _convert(args: argparse.Namespace) -> int:
    from abot.data.convert import convert
    from abot.data.plan import Reencode
    from abot.data.source import parse_source

    sources = [parse_source(s) for s in args.sources]
    slurm = None
    if args.slurm_partition:
        from abot.data.engine import Slurm  # datatrove: a local run imports it later

        slurm = Slurm(
            partition=args.slurm_partition,
            time=args.slurm_time,
            cpus_per_task=args.slurm_cpus,
            mem_per_cpu_gb=args.slurm_mem,
            max_parallel=args.slurm_max_parallel,
            env_command=args.slurm_env,
        )
    convert(
        sources,
        args.out,
        cleaning=_cleaning(args.set),
        workers=args.workers,
        reencode=Reencode(args.reencode, args.codec) if args.reencode else None,
        copy_videos=args.copy_videos,
        episodes_per_task=args.episodes_per_task,
        slurm=slurm,
    )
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
        noise=args.noise,
        workers=args.workers,
    )
    return 0


def _policy_factory(spec: str, suite: str, through_unified: bool) -> Callable[[], Policy]:
    import functools

    from abot.sim import evaluate as ev

    if spec == "expert":
        base: Callable[[], Policy] = ev.Expert
    elif spec.startswith("replay:"):
        base = functools.partial(ev.Replay.from_dataset, spec.removeprefix("replay:"))
    else:
        raise ValueError(
            f"--policy {spec!r}: expected expert, replay:DATASET or a checkpoint folder"
        )
    if not through_unified:
        return base
    from abot.data.source import Source
    from abot.sim.suites import get_suite

    spec_ = Source.from_preset(get_suite(suite).preset, ".").spec
    return functools.partial(ev.unified_wrapper, base, spec_)


def _remote_eval(args: argparse.Namespace) -> None:
    """A policy behind ``abot serve`` in the harness (it re-plans every ``--execute`` steps)."""
    import functools

    from abot.serve import RemotePolicy
    from abot.sim.evaluate import EvalConfig, evaluate
    from abot.sim.suites import get_suite

    if args.steps is not None or args.through_unified:
        raise ValueError(
            "--steps and --through-unified do not apply to a served policy (give --steps to "
            "abot serve; it returns native actions)"
        )
    probe = RemotePolicy(args.policy, args.token)
    meta = probe.metadata
    probe.close()
    cfg = EvalConfig(
        suite=args.suite,
        tasks=tuple(args.tasks or get_suite(args.suite).default_tasks),
        episodes=args.episodes,
        seed=args.seed,
        execute=1,
        time_limit=args.time_limit,
        cameras=tuple(meta["image_keys"]),
        size=meta["image_size"] or args.size,
        videos=args.videos,
    )
    factory = functools.partial(RemotePolicy, args.policy, args.token, args.execute)
    evaluate(cfg, factory, args.out, workers=args.workers)


def _serve(args: argparse.Namespace) -> int:
    import os

    from abot.policy.inference import TrainedPolicy
    from abot.serve import PolicyServer

    policy = TrainedPolicy(
        args.run, dataset=args.embodiment, steps=args.steps, seed=args.seed, device=args.device
    )
    token = args.token or os.environ.get("ABOT_SERVE_TOKEN") or None
    PolicyServer(
        policy,
        host=args.host,
        port=args.port,
        inputs=args.inputs,
        token=token,
        prompt=args.prompt,
        max_bytes=args.max_mb << 20,
    ).serve_forever()
    return 0


def _sim_eval(args: argparse.Namespace) -> int:
    from abot.sim.evaluate import EvalConfig, evaluate
    from abot.sim.suites import EVAL, RECORD, get_suite

    if args.perturbation:
        if args.suite != "libero":
            raise ValueError(f"--perturbation: only the libero suite has them, not {args.suite}")
        from abot.sim import libero_suite

        base = args.tasks or get_suite("libero").default_tasks
        args.tasks = [libero_suite.perturbed(t, args.perturbation) for t in base]
    if args.policy.startswith(("ws://", "wss://")):
        _remote_eval(args)
        return 0
    if args.policy not in ("expert",) and not args.policy.startswith("replay:"):
        _closed_loop(args, args.policy, time_limit=args.time_limit)
        return 0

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
    evaluate(cfg, factory, args.out, workers=args.workers)
    return 0


def _train(args: argparse.Namespace) -> int:
    from abot.policy.config import load_config, override
    from abot.policy.train import close_process_group, train

    pairs = [f"data.path={args.data}"] if args.data else []
    pairs += [f"out={args.out}"] if args.out else []
    cfg = override(load_config(args.config), [*pairs, *args.set])
    try:
        print(train(cfg))
    finally:
        close_process_group()
    return 0


class _ClosedLoopExtra(TypedDict, total=False):
    """The keywords of :func:`abot.sim.evaluate.closed_loop` that a caller may add."""

    time_limit: float


def _closed_loop(
    args: argparse.Namespace, checkpoint: str, **extra: Unpack[_ClosedLoopExtra]
) -> None:
    """A trained checkpoint in the simulation harness (`abot eval` and `abot sim eval`)."""
    from abot.sim.evaluate import closed_loop

    closed_loop(
        checkpoint,
        args.suite,
        tuple(args.tasks or ()) or None,
        args.episodes,
        args.out,
        steps=args.steps,
        execute=args.execute,
        seed=args.seed,
        videos=args.videos,
        workers=args.workers,
        **extra,
    )


def _eval(args: argparse.Namespace) -> int:
    from abot.policy.validation import mae_table, validation_mae

    print("validation MAE (unified units):")
    print(mae_table(validation_mae(args.checkpoint, steps=args.steps)))
    if args.suite:
        _closed_loop(args, args.checkpoint)
    return 0


# The extra (pyproject.toml) that brings each top-level module a command may miss.
EXTRAS = {
    "data": {
        "pyarrow",
        "pandas",
        "av",
        "PIL",
        "lingua",
        "datatrove",
        "loguru",
        "multiprocess",
        "matplotlib",
        "tqdm",
        "torch",
    },
    "train": {"torchvision", "safetensors", "transformers"},
    "serve": {"websockets", "msgpack"},
    "sim": {"lerobot", "metaworld", "gym_aloha", "mujoco", "dm_control", "scipy", "datasets"},
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``abot``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="abot", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo", help="record, convert, train the small AML policy and evaluate it closed-loop"
    )
    demo.add_argument("--out", help="results folder (default runs/demo, runs/demo-state)")
    demo.add_argument("--episodes", type=int, default=20, help="recorded per task")
    demo.add_argument("--eval-episodes", type=int, default=10, help="evaluated per task")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--workers", type=int, default=2)
    demo.add_argument("--tasks", nargs="*", help="MetaWorld tasks (default: MT10)")
    demo.add_argument(
        "--noise", type=float, default=0.0, help="recording noise (abot sim record --noise)"
    )
    demo.add_argument(
        "--cameras",
        nargs="+",
        metavar="SIM[=NAME]",
        help="MetaWorld cameras to record and train on, with their dataset names "
        "(default: corner=main behindGripper=wrist)",
    )
    demo.add_argument(
        "--state",
        action="store_true",
        help="privileged state (MetaWorld's 39-D observation) instead of camera images",
    )
    demo.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a training setting, e.g. policy.head=mlp (abot train --help lists them)",
    )
    fk = sub.add_parser(
        "fk-demo",
        help="convert a real arm's joint trajectory to end-effector deltas, checked against "
        "Pinocchio",
    )
    fk.add_argument("--arm", default="panda", help="panda, ur5, so101 or kinova")
    fk.add_argument("--steps", type=int, default=2000, help="trajectory length")
    fk.add_argument("--seed", type=int, default=0)
    from abot.policy.config import settings_help

    tr = sub.add_parser(
        "train",
        help="train the AML policy on a UniACT dataset",
        epilog=settings_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tr.add_argument(
        "--config",
        default="default",
        help="a recipe (default, pretrain, sft, demo) or a run's config.json (JSON or YAML)",
    )
    tr.add_argument("--data", help="the UniACT dataset folder")
    tr.add_argument("--out", help="run folder (resumed if it holds a checkpoint)")
    tr.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting, e.g. optim.lr=1e-4 or data.cameras=[main,wrist]",
    )
    evp = sub.add_parser("eval", help="validation MAE and closed-loop success of a checkpoint")
    evp.add_argument("checkpoint", help="a checkpoint folder or a training run folder")
    evp.add_argument(
        "--suite", choices=["metaworld", "aloha", "libero"], help="also run closed loop"
    )
    evp.add_argument("--tasks", nargs="*")
    evp.add_argument("--episodes", type=int, default=10)
    evp.add_argument("--steps", type=int, default=None, help="Euler steps (default: trained)")
    evp.add_argument("--execute", type=int, default=8)
    evp.add_argument("--seed", type=int, default=0)
    evp.add_argument("--videos", type=int, default=0)
    evp.add_argument("--workers", type=int, default=None)
    evp.add_argument("--out", default="runs/eval")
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
    conv.add_argument(
        "--workers", type=int, default=None, help="local task processes (default: CPUs)"
    )
    conv.add_argument(
        "--episodes-per-task", type=int, default=64, help="episodes of one source per task"
    )
    conv.add_argument(
        "--reencode",
        type=int,
        metavar="SIZE",
        help="decode every kept frame, resize it to SIZE x SIZE and encode it again "
        "(default: keep the sources' videos and PNG bytes as they are)",
    )
    conv.add_argument("--codec", choices=["av1", "h264"], default="av1", help="with --reencode")
    conv.add_argument(
        "--copy-videos", action="store_true", help="copy source videos (default: hard links)"
    )
    slurm = conv.add_argument_group(
        "Slurm", "submit the tasks as a Slurm job array instead of running them here"
    )
    slurm.add_argument("--slurm-partition", help="the partition; submits instead of running")
    slurm.add_argument("--slurm-time", default="04:00:00", help="time limit per task")
    slurm.add_argument("--slurm-cpus", type=int, default=1, help="CPUs per task")
    slurm.add_argument("--slurm-mem", type=int, default=4, help="GB of memory per CPU")
    slurm.add_argument(
        "--slurm-max-parallel", type=int, default=-1, help="tasks at once (default: no limit)"
    )
    slurm.add_argument(
        "--slurm-env", help="shell command run first in each job (default: activate this venv)"
    )
    conv.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a cleaning threshold of abot.data.cleaning.CleaningConfig, e.g. "
        "max_length_z=4",
    )
    rep = sub.add_parser("sampling-report", help="sampling diagnostics of a UniACT mix as PNGs")
    rep.add_argument("dataset", help="a UniACT dataset folder")
    rep.add_argument("--out", required=True, help="folder for the PNG files")
    rep.add_argument("--single-arm-share", type=float, default=0.5)
    rep.add_argument("--budget", type=int, default=10_000, help="largest T of Coverage@T")
    sim = sub.add_parser("sim", help="simulated sources and closed-loop evaluation")
    simsub = sim.add_subparsers(dest="sim_command", required=True)
    rec = simsub.add_parser("record", help="scripted experts -> a LeRobot v3.0 dataset")
    rec.add_argument("--suite", required=True, choices=["metaworld", "aloha", "libero"])
    rec.add_argument(
        "--tasks",
        nargs="*",
        help="default: MetaWorld's MT10 / both ALOHA tasks / LIBERO's scripted tasks",
    )
    rec.add_argument("--episodes", type=int, default=10, help="per task")
    rec.add_argument("--cameras", nargs="*", help="default: the suite's first (corner / top)")
    rec.add_argument("--size", type=int, default=128)
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--out", required=True)
    rec.add_argument("--keep-failures", action="store_true", help="also write failed episodes")
    rec.add_argument(
        "--noise", type=float, default=0.0, help="std of noise on the executed actions (DART)"
    )
    rec.add_argument("--workers", type=int, default=None)
    ev = simsub.add_parser("eval", help="closed-loop success rates of a policy")
    ev.add_argument(
        "--policy",
        required=True,
        help="expert, replay:DATASET, a checkpoint, or ws://HOST:PORT (abot serve)",
    )
    ev.add_argument("--token", help="the shared token of a policy server (ws://)")
    ev.add_argument("--steps", type=int, default=None, help="Euler steps of a checkpoint")
    ev.add_argument("--suite", required=True, choices=["metaworld", "aloha", "libero"])
    ev.add_argument("--tasks", nargs="*")
    ev.add_argument(
        "--perturbation",
        choices=["language", "objects", "positions", "task"],
        help="libero: the same tasks in the package's perturbed variant of their suite",
    )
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
    srv = sub.add_parser(
        "serve", help="serve a checkpoint over a websocket (openpi's protocol; GET /healthz)"
    )
    srv.add_argument("run", help="a checkpoint, a training run folder or a saved policy")
    srv.add_argument(
        "--embodiment", help="which member of the training mix (dataset or embodiment name)"
    )
    srv.add_argument("--host", default="127.0.0.1", help="0.0.0.0 to serve other machines")
    srv.add_argument("--port", type=int, default=8000)
    srv.add_argument(
        "--inputs",
        default="abot",
        choices=["abot", "libero", "aloha"],
        help="observation keys: abot's, or those of openpi's LIBERO / ALOHA example clients",
    )
    srv.add_argument(
        "--token",
        help="shared token; clients send 'Authorization: Api-Key TOKEN' "
        "(default: $ABOT_SERVE_TOKEN; none: anyone may call)",
    )
    srv.add_argument("--prompt", default="", help="instruction when a client sends none")
    srv.add_argument("--steps", type=int, default=None, help="Euler steps (default: trained)")
    srv.add_argument("--seed", type=int, default=0)
    srv.add_argument("--device", default="cpu")
    srv.add_argument("--max-mb", type=int, default=16, help="largest request in MiB")
    args = parser.parse_args(argv)
    try:
        if args.command == "demo":
            from abot.demo import parse_cameras, run
            from abot.sim.metaworld_suite import TRAIN_TASKS

            tasks = tuple(args.tasks or TRAIN_TASKS)
            out = args.out or ("runs/demo-state" if args.state else "runs/demo")
            cameras = parse_cameras(args.cameras) if args.cameras is not None else None
            return run(
                out,
                args.episodes,
                args.eval_episodes,
                args.seed,
                args.workers,
                args.set,
                tasks,
                state=args.state,
                noise=args.noise,
                cameras=cameras,
            )
        if args.command == "fk-demo":
            from abot.fk_demo import run as fk_run

            return fk_run(arm=args.arm, steps=args.steps, seed=args.seed)
        if args.command == "train":
            return _train(args)
        if args.command == "eval":
            return _eval(args)
        if args.command == "convert":
            return _convert(args)
        if args.command == "sampling-report":
            return _sampling_report(args)
        if args.command == "serve":
            return _serve(args)
        if args.command == "sim":
            return _sim_record(args) if args.sim_command == "record" else _sim_eval(args)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"abot: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        root = (e.name or "").split(".")[0]
        extra = next((x for x, mods in EXTRAS.items() if root in mods), None)
        hint = f" (abot {args.command} needs: pip install 'abot[{extra}]')" if extra else ""
        if root == "pinocchio":
            hint = " (the check against Pinocchio needs: pip install pin==4.1.0)"
        print(f"abot: error: {e}{hint}", file=sys.stderr)
        return 2
    return 2
