"""One conversion task: a range of one source's episodes converted, checked and written.

For each episode the native actions and states become unified actions (T, 14), unified states
(T, 14) and the action mask (``abot_core``), and the cleaning rules on numbers and frames run —
the image rules on ``CleaningConfig.frames_per_episode`` evenly spaced frames per camera, never
on every frame. The rows of the episodes they keep go to ``parts/<rank>.arrow`` in the member's
column layout, but for ``task_index`` (still the source's) and ``subtask_index`` (added at the
end, with the instructions' verdicts); PNG image bytes are copied as they are and video cameras
have no column. Then ``parts/<rank>.json`` records every episode's verdict. Both appear by
rename, the record last, so a task is done exactly when its record exists. Neither torch nor
lerobot is imported here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from abot import keys
from abot.data import cleaning as cl
from abot.data import uniact as u
from abot.data.images import resize
from abot.data.lerobot_io import DatasetFormatError, EpisodeReader, fixed_list
from abot.data.plan import Plan, SourcePlan
from abot.data.video import VideoWriter
from abot_core.codec import UNIFIED_DIM, to_unified, unified_state
from abot_core.rotation import rotvec_continuous

PARTS = "parts"
PROGRESS = "progress"


def part_paths(work: Path, rank: int) -> tuple[Path, Path]:
    """The rows and the record of task ``rank``."""
    base = work / PARTS / f"{rank:05d}"
    return base.with_suffix(".arrow"), base.with_suffix(".json")


def video_part(work: Path, rank: int, camera: str) -> Path:
    """Task ``rank``'s re-encoded video of ``camera``."""
    return work / PARTS / f"{rank:05d}.{camera}.mp4"


def _atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    write(tmp)
    os.replace(tmp, path)


def run_task(plan: Plan, rank: int, work: Path) -> None:
    """Converts, checks and writes the episodes of task ``rank``."""
    index, first, stop = plan.tasks[rank]
    p = plan.sources[index]
    rows_path, record_path = part_paths(work, rank)
    (work / PARTS).mkdir(parents=True, exist_ok=True)
    (work / PROGRESS).mkdir(exist_ok=True)
    reader = EpisodeReader(p.source.root, p.info, p.episodes, first, stop)
    writers: dict[str, VideoWriter] = {}  # re-encoding: opened at the first kept episode
    tables, records = [], []
    with open(work / PROGRESS / f"{rank:05d}", "wb", buffering=0) as progress:
        for pos in range(first, stop):
            record, table = _episode(plan, p, reader, pos)
            if table is not None and plan.reencode is not None:
                _reencode(plan, p, reader, pos, record, work, rank, writers)
            records.append(record)
            if table is not None:
                tables.append(table)
            progress.write(b".")
    for cam, w in writers.items():
        w.close()
        os.replace(w.path, video_part(work, rank, cam))
    reader.close()
    if tables:
        table = pa.concat_tables(tables)

        def write_rows(path: Path) -> None:
            with pa.OSFile(str(path), "wb") as f, pa.ipc.new_file(f, table.schema) as w:
                w.write_table(table)

        _atomic(rows_path, write_rows)
    _atomic(record_path, lambda path: path.write_text(json.dumps({"episodes": records})))


def _episode(
    plan: Plan,
    p: SourcePlan,
    reader: EpisodeReader,
    pos: int,
) -> tuple[dict[str, Any], pa.Table | None]:
    """One episode's record and, when kept, its rows."""
    s, cfg = p.source, plan.cfg
    ep = int(p.episodes.index[pos])
    rows = reader.rows(pos, [s.action_key, s.state_key, "timestamp", "frame_index", "task_index"])
    actions, states = fixed_list(rows, s.action_key), fixed_list(rows, s.state_key)
    length = len(actions)
    dropped: list[str] = []
    details: list[str] = []
    unified: np.ndarray
    ustate: np.ndarray
    unified = ustate = np.zeros((length, UNIFIED_DIM))
    mask = np.asarray(s.spec.mask, dtype=bool)
    try:
        unified, mask = to_unified(actions, states, s.spec)
        ustate = unified_state(states, s.spec)
        for o in (3, 10):  # no flips of the rotation vector near pi within an episode
            ustate[:, o : o + 3] = rotvec_continuous(ustate[:, o : o + 3])
    except ValueError as e:
        dropped.append(cl.INVALID_VALUES)
        details.append(f"{cl.INVALID_VALUES}: {e}")
    if p.length_outlier[pos]:
        dropped.append(cl.ABNORMAL_LENGTH)
        among = "its task's" if p.length_own_task[pos] else "the dataset's"
        details.append(
            f"{cl.ABNORMAL_LENGTH}: {length} frames, {among} median {p.length_median[pos]:g}"
        )
    if not dropped and (why := cl.jump(unified, ustate, mask, cfg)) is not None:
        dropped.append(cl.ACTION_JUMP)
        details.append(f"{cl.ACTION_JUMP}: {why}")
    stamps = fixed_list(rows, "timestamp")[:, 0]
    why = cl.timestamp_problem(stamps, p.fps, length, p.episodes.video_seconds(pos), cfg)
    if why is not None:
        dropped.append(cl.TIMESTAMP_MISMATCH)
        details.append(f"{cl.TIMESTAMP_MISMATCH}: {why}")
    if not dropped and p.cameras:
        at = cl.sample_positions(length, cfg)
        for cam in p.cameras:
            found = cl.check_frames(reader.images(pos, cam.key, at, exact=False), cfg)
            if found is not None:
                dropped.append(found[0])
                details.append(f"{found[0]}: {cam.key}: {found[1]}")
    task_index = fixed_list(rows, "task_index", np.int64)[:, 0]
    unknown = set(task_index.tolist()) - set(p.task_text)
    if unknown:
        raise DatasetFormatError(
            f"{s.root}: episode {ep} uses task_index {min(unknown)}, which "
            "meta/tasks.parquet does not list"
        )
    excluded = any(k in p.info["features"] for k in s.exclude_cameras)
    refined = [cl.EXCLUDED_CAMERA] if excluded else []
    record: dict[str, Any] = {
        "episode": ep,
        "frames": length,
        "kept": not dropped,
        "dropped": dropped,
        "refined": refined,
        "details": details,
        "tasks": sorted(set(task_index.tolist())),
    }
    if dropped:
        return record, None
    columns: dict[str, pa.Array] = {
        keys.ACTION: u.fixed(unified, pa.float64()),
        keys.STATE: u.fixed(ustate, pa.float64()),
        keys.NATIVE_STATE: u.fixed(states.astype(np.float32), pa.float32()),
        keys.ACTION_MASK: u.fixed(np.tile(mask, (length, 1)), pa.bool_()),
        keys.SOURCE_EPISODE: pa.array(np.full(length, ep, dtype=np.int64)),
        "timestamp": pa.array(stamps.astype(np.float32)),
        "frame_index": pa.array(fixed_list(rows, "frame_index", np.int64)[:, 0]),
        "task_index": pa.array(task_index),
    }
    videos: dict[str, list[float]] = {}
    for cam in p.cameras:
        if plan.reencode is not None:
            continue
        if cam.video:
            chunk, file = p.episodes.video_index[cam.key][pos]
            start, end = p.episodes.video_span[cam.key][pos]
            videos[cam.name] = [int(chunk), int(file), float(start), float(end)]
        else:
            column = reader.rows(pos, [cam.key])[cam.key]
            columns[keys.IMAGE_PREFIX + cam.name] = column.combine_chunks()
    record["videos"] = videos
    return record, pa.table(columns)


def _reencode(
    plan: Plan,
    p: SourcePlan,
    reader: EpisodeReader,
    pos: int,
    record: dict[str, Any],
    work: Path,
    rank: int,
    writers: dict[str, VideoWriter],
) -> None:
    """Appends a kept episode's frames, resized, to the task's own video of each camera."""
    assert plan.reencode is not None
    length = record["frames"]
    for cam in p.cameras:
        w = writers.get(cam.name)
        if w is None:
            path = video_part(work, rank, cam.name)
            w = writers[cam.name] = VideoWriter(
                path.with_name(path.name + ".tmp.mp4"),
                p.fps,
                plan.reencode.size,
                plan.reencode.codec,
            )
        frames = reader.images(pos, cam.key, np.arange(length))
        record["videos"][cam.name] = [w.frames / p.fps, (w.frames + length) / p.fps]
        w.add(resize(np.stack(frames), w.size))
