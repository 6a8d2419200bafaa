"""LeRobot sources → one cleaned UniACT mix (:mod:`abot.data.uniact`), at storage speed.

1. *Plan*, in this process (:mod:`abot.data.plan`): sources checked, metadata read, the work
   cut into tasks of contiguous episodes of one source. ``OUT.partial/`` holds the plan and its
   fingerprint, and a lock while a conversion runs there.
2. *Tasks*, on datatrove's executors (:mod:`abot.data.engine`): local processes by default, a
   Slurm job array when asked. Each task converts and checks its episodes and writes their rows
   (:mod:`abot.data.stage`).
3. *Finish* (:mod:`abot.data.finalize`): the parts become the members' data files and meta in
   ``OUT.partial/out``, which is renamed to ``OUT``; ``OUT`` appears only complete.

Sources are read with pyarrow and PyAV and never written to; a killed conversion resumes from
its finished tasks, and a rerun with different inputs is refused.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from abot.data.cleaning import CleaningConfig, InstructionVerdict, Report, Translate
from abot.data.plan import (
    EPISODES_PER_TASK,
    Plan,
    Reencode,
    fingerprint,
    instructions,
    make_plan,
)
from abot.data.source import Source
from abot.data.stage import PROGRESS

_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")


class ConversionError(ValueError):
    """A conversion that cannot start or finish (the message says why)."""


def convert(
    sources: Sequence[Source],
    out: str | Path,
    *,
    cleaning: CleaningConfig | None = None,
    translate: Translate | None = None,
    workers: int | None = None,
    reencode: Reencode | None = None,
    copy_videos: bool = False,
    episodes_per_task: int = EPISODES_PER_TASK,
    slurm: Any = None,
    progress: bool = True,
) -> Report | None:
    """Converts ``sources`` into one UniACT mix at ``out``.

    Args:
        sources: the sources, with distinct names (each becomes ``out/datasets/<name>``).
        out: the output folder; must not exist (a ``OUT.partial`` folder from a killed run of
            the same conversion is resumed).
        cleaning: thresholds of the cleaning rules.
        translate: hook for non-English instructions (default: drop and report).
        workers: local task processes (default: CPU count; 1 runs the tasks in this process).
        reencode: decode, resize and encode every kept frame again (default: the source's
            video streams and PNG bytes are kept as they are).
        copy_videos: copy the source videos instead of hard-linking them.
        episodes_per_task: episodes of one source per task.
        slurm: an :class:`abot.data.engine.Slurm`: submit the tasks to Slurm instead and
            return None at once (the output appears when the final job has run).
        progress: print a progress bar and the summary table.

    Returns:
        The cleaning report (also saved in the output's meta).

    Raises:
        ConversionError: ``out`` exists or overlaps a source, bad or duplicate names, a
            different conversion's partial output, or no episode left.
        SourceError: a source that cannot be converted (nothing is written).
    """
    cfg = cleaning or CleaningConfig()
    out = Path(out).resolve()
    partial = out.with_name(out.name + ".partial")
    if out.exists():
        raise ConversionError(f"{out} already exists; choose another --out or remove it")
    names = [s.name for s in sources]
    if not sources or len(set(names)) != len(names):
        raise ConversionError(f"need at least one source and distinct dataset names, got {names}")
    bad = [n for n in names if not _NAME.fullmatch(n)]
    if bad:
        raise ConversionError(
            f"dataset name {bad[0]!r}: use letters, digits, '_', '.' and '-' (it names a folder)"
        )
    for s in sources:
        if out.is_relative_to(s.root) or s.root.is_relative_to(out):
            raise ConversionError(f"--out {out} overlaps source {s.name!r} at {s.root}")
    # Loading the language models takes seconds and holds the GIL: a forked process loads
    # them now and checks the instructions while this one plans and the tasks run.
    checker = _Checker(cfg, translate) if slurm is None else None
    try:
        plan = make_plan(sources, cfg, translate, reencode, episodes_per_task)
        lock = _claim(partial, fingerprint(plan))
    except BaseException:
        if checker is not None:
            checker.close()
        raise
    try:
        from abot.data import engine

        engine.save_plan(partial, plan)
        if slurm is not None:
            # The final job takes the lock itself, whenever Slurm runs it.
            lock.close()
            logs = out.with_name(out.name + ".slurm")
            job = engine.submit_slurm(
                partial, out, len(plan.tasks), slurm, copy_videos, translate, logs
            )
            if progress:
                print(
                    f"submitted {len(plan.tasks)} tasks; {out} appears when Slurm job {job} "
                    f"has run (logs: {logs})",
                    file=sys.stderr,
                )
            return None
        assert checker is not None
        checker.check(instructions(plan))
        t0 = time.perf_counter()
        with _Progress(partial, plan, progress):
            engine.run_local(partial, len(plan.tasks), workers or os.cpu_count() or 1)
        tasks = time.perf_counter() - t0
        report, frames = finish(plan, partial, out, copy_videos, checker.result())
    finally:
        lock.close()
        if checker is not None:
            checker.close()
    if progress:
        total = time.perf_counter() - t0
        print(report.table())
        print(
            f"wrote {out}: {frames} frames; tasks {tasks:.1f} s, finishing {total - tasks:.1f} s "
            f"({frames / max(total, 1e-9):.0f} frames/s)",
            file=sys.stderr,
        )
    return report


def finish(
    plan: Plan,
    work: Path,
    out: Path,
    copy_videos: bool,
    verdicts: dict[tuple[int, str], InstructionVerdict],
) -> tuple[Report, int]:
    """Builds the mix from the finished tasks in ``work`` and renames it to ``out``."""
    from abot.data.finalize import finalize
    from abot.keys import META_REPORT

    built = work / "out"
    report, frames = finalize(plan, work, built, verdicts, copy_videos)
    if frames == 0:
        raise ConversionError(f"no episode survived cleaning; see {built / META_REPORT}")
    os.replace(built, out)
    shutil.rmtree(work)
    return report, frames


def _claim(partial: Path, fingerprint: dict[str, Any]) -> IO[str]:
    """Creates ``partial`` or checks that it belongs to this same conversion, and locks it
    against a second run; returns the open lock file (the lock lasts until it is closed)."""
    plan_file = partial / "plan.json"
    if partial.exists():
        try:
            old = json.loads(plan_file.read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        if old != fingerprint:
            differ = sorted(k for k in fingerprint if old.get(k) != fingerprint[k])
            raise ConversionError(
                f"{partial} holds a different or unreadable conversion (differs in: "
                f"{', '.join(differ) or 'everything'}); remove it to start over"
            )
    else:
        partial.mkdir(parents=True)
        tmp = plan_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(fingerprint, indent=1))
        os.replace(tmp, plan_file)
    return lock(partial)


def lock(work: Path) -> IO[str]:
    """Takes the conversion's lock on ``work``; returns the open file holding it.

    Raises:
        ConversionError: another process holds it.
    """
    held = open(work / "lock", "w")  # noqa: SIM115 - held until the caller closes it
    try:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        held.close()
        raise ConversionError(f"{work} is in use by another conversion") from None
    return held


def die_with_parent() -> None:
    """Has the kernel end this (forked) process when its parent dies: a helper process would
    otherwise outlive a killed conversion, holding its output pipes open."""
    import ctypes
    import signal

    ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() == 1:  # the parent died before the call
        os._exit(1)


class _Checker:
    """Instruction verdicts from a forked process (nothing is pickled on the way in, so any
    translate hook works): it loads the language models at once, then checks the texts that
    :meth:`check` sends; :meth:`result` waits for the verdicts or raises the child's error."""

    def __init__(self, cfg: CleaningConfig, translate: Translate | None) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        self._texts, send = ctx.Pipe(duplex=False)
        self._send = send
        self._out = ctx.SimpleQueue()
        self._process = ctx.Process(target=self._run, args=(cfg, translate), daemon=True)
        self._process.start()

    def _run(self, cfg: CleaningConfig, translate: Translate | None) -> None:
        from abot.data import cleaning as cl

        die_with_parent()
        try:
            cl.is_english("warm up", cfg)  # loads the models
            texts = self._texts.recv()
            self._out.put((True, {k: cl.check_instruction(k[1], cfg, translate) for k in texts}))
        except BaseException as e:  # noqa: BLE001 - handed to the parent as it is
            self._out.put((False, e))

    def check(self, texts: list[tuple[int, str]]) -> None:
        self._send.send(texts)

    def result(self) -> dict[tuple[int, str], InstructionVerdict]:
        ok, value = self._out.get()
        if not ok:
            raise value
        return value

    def close(self) -> None:
        if self._process.is_alive():
            self._process.kill()
        self._process.join()


class _Progress:
    """A bar of episodes done, read from the tasks' progress files while they run."""

    def __init__(self, work: Path, plan: Plan, show: bool) -> None:
        self.folder, self.show = work / PROGRESS, show
        self.total = sum(len(p.episodes.index) for p in plan.sources)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _done(self) -> int:
        files = self.folder.glob("*") if self.folder.is_dir() else []
        return sum(f.stat().st_size for f in files)

    def _run(self) -> None:
        # Its first write comes after the workers are forked (a lock held by this thread at a
        # fork would stay held in the child).
        while not self._stop.wait(0.25):
            self._bar.update(self._done() - self._bar.n)

    def __enter__(self) -> _Progress:
        if self.show:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc="converting", unit="ep", file=sys.stderr)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self.show:
            self._thread.join()
            self._bar.update(self._done() - self._bar.n)
            self._bar.close()
