"""The conversion's tasks on datatrove's executors: local processes by default, a Slurm job
array when asked (with the final step as a dependent job).

A task's step holds only the work folder's path; each process loads the plan from
``plan.pkl`` there once. datatrove skips the tasks whose completion it has recorded, and a task
redone after a kill rewrites its parts atomically, so a rerun never loses or repeats an episode.
"""

from __future__ import annotations

import os
import pickle
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datatrove.executor import LocalPipelineExecutor
from loguru import logger

from abot.data.plan import Plan

PLAN = "plan.pkl"
_plans: dict[str, Plan] = {}


def save_plan(work: Path, plan: Plan) -> None:
    """Writes the plan the tasks load (atomically)."""
    tmp = work / f"{PLAN}.{os.getpid()}.tmp"
    tmp.write_bytes(pickle.dumps(plan))
    os.replace(tmp, work / PLAN)
    _plans[str(work)] = plan  # forked workers inherit it


def load_plan(work: Path) -> Plan:
    """The plan of the conversion in ``work``, read once per process."""
    key = str(work)
    if key not in _plans:
        _plans[key] = pickle.loads((work / PLAN).read_bytes())
    return _plans[key]


class StageStep:
    """datatrove's pipeline step of conversion task ``rank`` (a plain callable)."""

    def __init__(self, work: Path, quiet: bool = False) -> None:
        self.work, self.quiet = str(work), quiet

    def __repr__(self) -> str:
        return f"abot conversion task ({self.work})"

    def __call__(self, data: Any, rank: int = 0, world_size: int = 1) -> Any:
        from abot.data.stage import run_task

        if self.quiet:  # a local worker: datatrove's progress lines would break our bar
            logger.disable("datatrove")
        run_task(load_plan(Path(self.work)), rank, Path(self.work))
        return data


class FinalizeStep:
    """The Slurm job after every task: checks the instructions, builds the mix and renames it
    into place."""

    def __init__(self, work: Path, out: Path, copy_videos: bool, translate: Any) -> None:
        self.work, self.out, self.copy_videos = str(work), str(out), copy_videos
        self.translate = translate

    def __repr__(self) -> str:
        return f"abot conversion finalize ({self.out})"

    def __call__(self, data: Any, rank: int = 0, world_size: int = 1) -> Any:
        from abot.data.convert import finish, lock
        from abot.data.plan import check_instructions

        held = lock(Path(self.work))
        try:
            plan = load_plan(Path(self.work))
            verdicts = check_instructions(plan, self.translate)
            finish(plan, Path(self.work), Path(self.out), self.copy_videos, verdicts)
        finally:
            held.close()
        return data


class _DieWithParent:
    """:func:`die_with_parent` as multiprocess's after-fork hook, for datatrove's Manager and
    pool processes (the hook registry holds its objects weakly: keep one alive)."""

    def __call__(self, _: object) -> None:
        from abot.data.convert import die_with_parent

        die_with_parent()


_die_with_parent = _DieWithParent()


def run_local(work: Path, tasks: int, workers: int) -> None:
    """Runs every unfinished task on this machine, ``workers`` at a time (1: in this
    process). Tasks log to ``work/engine/logs/``; errors reach the console."""
    import multiprocess.util

    # pyarrow imports pandas at its first table (0.7 s here): imported once before the fork,
    # it costs the workers nothing.
    import pandas  # noqa: F401

    multiprocess.util.register_after_fork(_die_with_parent, _die_with_parent)
    logger.disable("datatrove")  # its console summary; our own progress bar says more
    try:
        # Forked workers start at once, with nothing to import; torch, which must not be forked
        # while in use, is never imported by a conversion. (Forkserver and spawn would import
        # the main module again, which fails for a script read from stdin.)
        _Local(
            [StageStep(work, quiet=True)],
            tasks=tasks,
            workers=max(1, min(workers, tasks)),
            logging_dir=str(work / "engine"),
            start_method="fork",
        ).run()
    finally:
        logger.enable("datatrove")


class _Local(LocalPipelineExecutor):
    """datatrove's local executor, its per-task log kept off the console: datatrove prints a
    task's INFO lines only for local rank 0, and local ranks mean nothing else to it."""

    def _run_for_rank(self, rank: int, local_rank: int = 0, node_rank: int = -1) -> Any:
        return super()._run_for_rank(rank, 1, node_rank)


@dataclass(frozen=True)
class Slurm:
    """Where and how the conversion's Slurm jobs run.

    The work folder (``OUT.partial``) and the sources must be on storage every node sees.
    ``env_command`` runs first in each job (default: activate this Python's virtual
    environment, if it runs in one).
    """

    partition: str
    time: str = "04:00:00"
    cpus_per_task: int = 1
    mem_per_cpu_gb: int = 4
    max_parallel: int = -1  # tasks running at once (-1: as many as Slurm grants)
    job_name: str = "abot-convert"
    env_command: str | None = None
    sbatch_args: dict[str, str] = field(default_factory=dict)


def submit_slurm(
    work: Path,
    out: Path,
    tasks: int,
    slurm: Slurm,
    copy_videos: bool,
    translate: Any,
    logs: Path,
) -> str:
    """Submits the tasks as a job array and the final step as a job that waits for it;
    returns the final job's id. datatrove's logs go to ``logs``."""
    from datatrove.executor.slurm import SlurmPipelineExecutor

    env = slurm.env_command
    if env is None and sys.prefix != sys.base_prefix:
        env = f"source {Path(sys.prefix) / 'bin' / 'activate'}"
    common: dict[str, Any] = {
        "time": slurm.time,
        "partition": slurm.partition,
        "env_command": env,
        "mem_per_cpu_gb": slurm.mem_per_cpu_gb,
        "sbatch_args": dict(slurm.sbatch_args),
        "requeue": False,
        "qos": "",
    }
    stage = SlurmPipelineExecutor(
        [StageStep(work)],
        tasks=tasks,
        workers=slurm.max_parallel,
        cpus_per_task=slurm.cpus_per_task,
        job_name=slurm.job_name,
        logging_dir=str(logs / "tasks"),
        slurm_logs_folder=str(logs / "slurm"),
        **common,
    )
    final = SlurmPipelineExecutor(
        [FinalizeStep(work, out, copy_videos, translate)],
        tasks=1,
        depends=stage,
        cpus_per_task=1,
        job_name=f"{slurm.job_name}-finalize",
        logging_dir=str(logs / "finalize"),
        slurm_logs_folder=str(logs / "slurm"),
        **common,
    )
    final.run()
    return str(final.job_id)
