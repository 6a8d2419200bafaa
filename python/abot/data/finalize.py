"""The last step of a conversion: the tasks' parts become the UniACT mix.

One pass over the parts in source and episode order numbers the kept episodes, writes each
member's data files and meta (:class:`abot.data.uniact.MemberWriter`), links or copies the
source videos that kept episodes use (or moves the re-encoded ones into place), and fills the
statistics — per episode, so the result does not depend on how the work was cut into tasks —
and the cleaning report.
"""

from __future__ import annotations

import json
import os
import shutil
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from abot import keys
from abot.data import cleaning as cl
from abot.data import uniact as u
from abot.data.cleaning import InstructionVerdict, Report
from abot.data.lerobot_io import fixed_list
from abot.data.plan import Plan, SourcePlan
from abot.data.stage import part_paths, video_part
from abot.data.stats import QUANTILES, GroupStats
from abot.data.video import stream_info
from abot_core.codec import UNIFIED_DIM, NormStats

# Rows per statistics update.
STATS_ROWS = 1 << 16


class IncompleteError(RuntimeError):
    """Finalising before every task has written its record."""


def finalize(
    plan: Plan,
    work: Path,
    out: Path,
    verdicts: dict[tuple[int, str], InstructionVerdict],
    copy_videos: bool = False,
) -> tuple[Report, int]:
    """Writes the mix into ``out`` (replaced if it exists) from the parts in ``work`` and the
    instructions' ``verdicts`` (:func:`abot.data.plan.check_instructions`); returns the report
    and the number of frames kept.

    Raises:
        IncompleteError: a task has not finished.
    """
    missing = [r for r in range(len(plan.tasks)) if not part_paths(work, r)[1].is_file()]
    if missing:
        raise IncompleteError(
            f"{len(missing)} of {len(plan.tasks)} conversion tasks have not finished "
            f"(first: task {missing[0]}); run the conversion again to do them"
        )
    if out.exists():
        shutil.rmtree(out)
    (out / "meta").mkdir(parents=True)
    report, stats = Report(), GroupStats()
    datasets: list[dict[str, Any]] = []
    frames = 0
    # The mix's subtask table: every kept subtask instruction, in source and episode order.
    subtasks: dict[str, int] = {}
    for p in plan.sources:
        for ep in sorted(p.subtasks):
            for _, _, text in p.subtasks[ep]:
                if (clean := verdicts[p.index, text].text) is not None:
                    subtasks.setdefault(clean, len(subtasks))
    for p in plan.sources:
        n = _member(plan, p, work, out, report, stats, verdicts, subtasks, copy_videos)
        frames += n
        if n:
            datasets.append(_entry(p, len(datasets)))
    if datasets:
        cameras = sorted({c for d in datasets for c in d["cameras"].values()})
        meta = {
            "format": u.FORMAT,
            "datasets": datasets,
            "embodiments": sorted({d["embodiment"] for d in datasets}),
            "cameras": cameras,
            "subtasks": list(subtasks),
            "cleaning": asdict(plan.cfg),
        }
        (out / keys.META_SOURCES).write_text(json.dumps(meta, indent=1))
        stats.save(out / keys.META_STATS)
    report.save(out / keys.META_REPORT)
    return report, frames


def _entry(p: SourcePlan, index: int) -> dict[str, Any]:
    s = p.source
    return {
        "index": index,
        "name": s.name,
        "path": f"{keys.DATASETS}/{s.name}",
        "embodiment": s.embodiment,
        "root": str(s.root),
        "fps": p.fps,
        "spec": s.spec.to_dict(),
        "cameras": dict(s.cameras),
        "exclude_cameras": list(s.exclude_cameras),
    }


def _member(
    plan: Plan,
    p: SourcePlan,
    work: Path,
    out: Path,
    report: Report,
    stats: GroupStats,
    verdicts: dict[tuple[int, str], InstructionVerdict],
    subtasks: dict[str, int],
    copy_videos: bool,
) -> int:
    """Writes source ``p``'s member; returns its frames (0: nothing kept, nothing written)."""
    s = p.source
    root = out / keys.DATASETS / s.name
    # The member's task table: its cleaned instructions, in the source's task order.
    tasks: dict[str, int] = {}
    member_task = np.full(max(p.task_text, default=0) + 1, -1, dtype=np.int64)
    for ti, text in sorted(p.task_text.items()):
        if (clean := verdicts[p.index, text].text) is not None:
            member_task[ti] = tasks.setdefault(clean, len(tasks))
    ranks = [r for r, (i, _, _) in enumerate(plan.tasks) if i == p.index]
    records = [json.loads(part_paths(work, r)[1].read_text())["episodes"] for r in ranks]
    for rec in (e for episodes in records for e in episodes):
        rec["rows"] = rec["kept"]  # the part holds its rows
        _instructions(p, rec, verdicts, subtasks)
        report.add(
            s.name, rec["episode"], rec["frames"], rec["dropped"], rec["refined"], rec["details"]
        )
    if not any(e["kept"] for episodes in records for e in episodes):
        return 0
    features = u.member_features(
        s.spec.state_dim, {c.name: _feature(plan, c, work, ranks) for c in p.cameras}
    )
    writer = u.MemberWriter(root, features, p.info["fps"], p.info.get("robot_type"))
    numbers = _Statistics(stats, s.name, s.embodiment, np.asarray(s.spec.mask, dtype=bool))
    linked: set[tuple[str, int, int]] = set()
    with ThreadPoolExecutor(1) as background:  # the writer, one part behind
        _parts(
            plan, p, work, root, ranks, records, member_task, numbers, writer, linked, background
        )
    numbers.close()
    names = {c.key: c.name for c in p.cameras}
    for key, chunk, file in sorted(linked):
        src = s.root / p.info["video_path"].format(
            video_key=key, chunk_index=chunk, file_index=file
        )
        dst = root / u.VIDEO_PATH.format(
            video_key=keys.IMAGE_PREFIX + names[key], chunk_index=chunk, file_index=file
        )
        _link(src, dst, copy_videos)
    writer.close(list(tasks), {k: v.to_dict() for k, v in numbers.plain.items()})
    return writer.frames


def _parts(
    plan: Plan,
    p: SourcePlan,
    work: Path,
    root: Path,
    ranks: list[int],
    records: list[list[dict[str, Any]]],
    member_task: np.ndarray,
    numbers: _Statistics,
    writer: u.MemberWriter,
    linked: set[tuple[str, int, int]],
    background: ThreadPoolExecutor,
) -> None:
    """Streams the tasks' parts of one source into its member, in order."""
    files = 0  # re-encoded files written per camera so far
    pending: Future[None] | None = None
    for rank, episodes in zip(ranks, records, strict=True):
        staged = [e for e in episodes if e["rows"]]
        kept = [e for e in staged if e["kept"]]
        if not kept:
            continue
        with pa.memory_map(str(part_paths(work, rank)[0])) as source:
            table = pa.ipc.open_file(source).read_all()
        starts = np.cumsum([0] + [e["frames"] for e in staged])
        table = pa.concat_tables(
            table.slice(starts[i], e["frames"]) for i, e in enumerate(staged) if e["kept"]
        )
        task = member_task[fixed_list(table, "task_index", np.int64)[:, 0]]
        sub = np.concatenate([e["subtask_index"] for e in kept])
        table = table.set_column(
            table.schema.get_field_index("task_index"), "task_index", pa.array(task)
        ).append_column(keys.SUBTASK_INDEX, pa.array(sub))
        numbers.add(fixed_list(table, keys.ACTION), fixed_list(table, keys.STATE))
        meta = []
        for e in kept:
            m: dict[str, Any] = {"tasks": e["instructions"]}
            for cam in p.cameras:
                key = f"videos/{keys.IMAGE_PREFIX}{cam.name}/"
                span = e["videos"].get(cam.name)
                if span is None:
                    continue
                if plan.reencode is not None:
                    chunk, file = divmod(files, u.CHUNKS_SIZE)
                    start, end = span
                else:
                    chunk, file, start, end = span
                    linked.add((cam.key, chunk, file))
                m |= {
                    key + "chunk_index": chunk,
                    key + "file_index": file,
                    key + "from_timestamp": start,
                    key + "to_timestamp": end,
                }
            meta.append(m)
        # pyarrow writes without the GIL: the file grows while the next part is read.
        if pending is not None:
            pending.result()
        pending = background.submit(writer.add, table, [e["frames"] for e in kept], meta)
        if plan.reencode is not None:
            chunk, file = divmod(files, u.CHUNKS_SIZE)
            for cam in p.cameras:
                dst = root / u.VIDEO_PATH.format(
                    video_key=keys.IMAGE_PREFIX + cam.name, chunk_index=chunk, file_index=file
                )
                _link(video_part(work, rank, cam.name), dst, copy=False)
            files += 1
    if pending is not None:
        pending.result()


def _instructions(
    p: SourcePlan,
    rec: dict[str, Any],
    verdicts: dict[tuple[int, str], InstructionVerdict],
    subtasks: dict[str, int],
) -> None:
    """Applies the verdicts on an episode's instructions and subtasks to its record: drops,
    refinements, its cleaned instructions and (when kept) its frames' subtask indices."""
    for ti in rec["tasks"]:
        v = verdicts[p.index, p.task_text[ti]]
        rec["dropped"] += v.dropped
        rec["refined"] += v.refined
        if v.dropped:
            rec["details"].append(f"{v.dropped[0]}: {v.detail}")
    sub = np.full(rec["frames"], -1, dtype=np.int64)
    for a, b, text in p.subtasks.get(rec["episode"], []):
        v = verdicts[p.index, text]
        if v.text is None:
            rec["refined"].append(cl.SUBTASK_DROPPED)
            rec["details"].append(
                f"{cl.SUBTASK_DROPPED}: frames [{a}, {b}): {v.dropped[0]} {v.detail}"
            )
        else:
            sub[a:b] = subtasks[v.text]
    rec["kept"] = not rec["dropped"]
    rec["subtask_index"] = sub
    rec["instructions"] = list(
        dict.fromkeys(str(verdicts[p.index, p.task_text[ti]].text) for ti in rec["tasks"])
    )


class _Statistics:
    """A member's unified actions and states into abot's statistics (masked dims left out) and
    lerobot's (``plain``: every dim), in blocks of ``STATS_ROWS`` rows whatever the tasks were,
    so that the result depends on the member's rows alone (an update per episode would also
    cost more: each call pays for a whole histogram)."""

    def __init__(self, stats: GroupStats, name: str, embodiment: str, mask: np.ndarray) -> None:
        self.stats, self.name, self.embodiment, self.mask = stats, name, embodiment, mask
        self.plain = {k: NormStats(UNIFIED_DIM, QUANTILES) for k in (keys.ACTION, keys.STATE)}
        self._rows: list[tuple[np.ndarray, np.ndarray]] = []
        self._n = 0

    def add(self, action: np.ndarray, state: np.ndarray) -> None:
        self._rows.append((action, state))
        self._n += len(action)
        while self._n >= STATS_ROWS:
            self._update(STATS_ROWS)

    def close(self) -> None:
        if self._n:
            self._update(self._n)

    def _update(self, n: int) -> None:
        action, state = (np.concatenate(x) for x in zip(*self._rows, strict=True))
        self.stats.add(self.name, self.embodiment, action[:n], state[:n], self.mask)
        self.plain[keys.ACTION].update(action[:n])
        self.plain[keys.STATE].update(state[:n])
        self._rows, self._n = [(action[n:], state[n:])], self._n - n


def _feature(plan: Plan, cam: Any, work: Path, ranks: list[int]) -> dict[str, Any]:
    """The member's feature entry of a camera: the source's, or the re-encoded stream's."""
    if plan.reencode is None:
        return dict(cam.feature)
    done = next(v for r in ranks if (v := video_part(work, r, cam.name)).is_file())
    size = plan.reencode.size
    return {
        "dtype": "video",
        "shape": [size, size, 3],
        "names": ["height", "width", "channel"],
        "info": stream_info(done),
    }


def _link(src: Path, dst: Path, copy: bool) -> None:
    """``dst`` as a hard link to ``src`` (a copy across file systems, or when asked)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not copy:
        try:
            os.link(src, dst)
            return
        except OSError:
            pass
    shutil.copyfile(src, dst)
