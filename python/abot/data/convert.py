"""LeRobot sources → one UniACT dataset (LeRobot v3.0, written by lerobot's own writer).

Two phases, both restartable:

1. *Staging*, parallel over episodes: each episode's native actions and states become unified
   actions (T, 14), unified states (T, 14) and the action mask, and the cleaning rules run. The
   result goes to ``OUT.partial/staging/<source>/<episode>.npz`` through a rename, so a killed
   run leaves whole files only and a rerun skips what is there.
2. *Writing*: the kept episodes, in source and episode order, go through lerobot's writer into
   ``OUT.partial/dataset``, then meta files (sources, statistics, cleaning report, subtasks)
   are added and the folder is renamed to ``OUT``. A killed write is redone from the staging
   files; ``OUT`` appears only complete.

Sources are read with pyarrow and never written to.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from abot.data import cleaning as cl
from abot.data.cleaning import CleaningConfig, Report, Translate
from abot.data.lerobot_io import (
    DatasetFormatError,
    EpisodeReader,
    Episodes,
    fixed_list,
    quiet_writer,
    read_episodes,
    read_tasks,
)
from abot.data.source import Source, SourceError
from abot.data.stats import GroupStats
from abot_core.codec import to_unified, unified_state
from abot_core.rotation import rotvec_continuous

# Columns of a UniACT dataset.
ACTION = "action"
STATE = "observation.state"
ACTION_MASK = "action_mask"
CAMERA_MASK = "camera_mask"
DATASET_INDEX = "dataset_index"
EMBODIMENT_INDEX = "embodiment_index"
SOURCE_EPISODE = "source_episode_index"
SUBTASK_INDEX = "subtask_index"
# The source's own state vector, zero-padded to the widest source (privileged-state policies).
NATIVE_STATE = "observation.native_state"
IMAGE_PREFIX = "observation.images."
# Meta files added to lerobot's.
META_SOURCES = "meta/abot_sources.json"
META_STATS = "meta/abot_stats.json"
META_REPORT = "meta/abot_cleaning_report.json"
INVALID_VALUES = "invalid_values"
# Frames per parallel writer process, at least (each pays a torch import of a few seconds).
FRAMES_PER_WRITER = 2000


class ConversionError(ValueError):
    """A conversion that cannot start or finish (the message says why)."""


@dataclass(frozen=True)
class _Plan:
    """What every staging job needs about its source (picklable, no open files)."""

    index: int
    source: Source
    info: dict[str, Any]
    episodes: Episodes
    length_outlier: np.ndarray  # (E,) bool
    length_median: np.ndarray  # (E,) the median length each episode was judged against
    length_own_task: np.ndarray  # (E,) bool: that median is its task's, not the dataset's
    subtasks: dict[int, list[tuple[int, int, str]]]


def convert(
    sources: Sequence[Source],
    out: str | Path,
    *,
    cleaning: CleaningConfig | None = None,
    translate: Translate | None = None,
    workers: int | None = None,
    writers: int | None = None,
    progress: bool = True,
) -> Report:
    """Converts ``sources`` into one UniACT dataset at ``out``.

    Args:
        sources: the sources, with distinct names.
        out: the output folder; must not exist (a ``OUT.partial`` folder from a killed run of
            the same conversion is resumed).
        cleaning: thresholds of the cleaning rules.
        translate: hook for non-English instructions (default: drop and report).
        workers: staging processes (default: CPU count; 1 stages in this process).
        writers: lerobot writer processes, each writing a shard that lerobot's aggregation
            then joins (default: up to ``workers``, one per 2,000 frames).
        progress: print a progress bar and the summary table.

    Returns:
        The cleaning report (also saved in the output's meta).

    Raises:
        ConversionError: ``out`` exists or lies inside a source, duplicate names, mismatched
            camera shapes, a different conversion's partial output, or no episode left.
        SourceError: a source whose columns or spec do not fit (nothing is written).
    """
    cfg = cleaning or CleaningConfig()
    out = Path(out).resolve()
    partial = out.with_name(out.name + ".partial")
    if out.exists():
        raise ConversionError(f"{out} already exists; choose another --out or remove it")
    names = [s.name for s in sources]
    if not sources or len(set(names)) != len(names):
        raise ConversionError(f"need at least one source and distinct dataset names, got {names}")
    for s in sources:
        if out.is_relative_to(s.root) or s.root.is_relative_to(out):
            raise ConversionError(f"--out {out} overlaps source {s.name!r} at {s.root}")
    report = Report()
    plans, refused = [], []
    for i, s in enumerate(sources):
        try:
            plans.append(_plan(i, s, cfg))
        except (SourceError, DatasetFormatError) as e:
            refused.append(f"  {s.name}: {e}")
    if refused:
        raise SourceError(
            f"refused ({cl.AMBIGUOUS_SPEC}; nothing was written):\n" + "\n".join(refused)
        )
    cameras = _camera_layout(plans)
    fps = float(plans[0].info["fps"])
    hook = "" if translate is None else getattr(translate, "__qualname__", repr(translate))
    lock = _claim(partial, _fingerprint(plans, cfg, cameras, hook))
    try:
        return _run(
            partial, out, plans, cfg, translate, cameras, fps, workers, writers, progress, report
        )
    finally:
        lock.close()


def _run(
    partial: Path,
    out: Path,
    plans: list[_Plan],
    cfg: CleaningConfig,
    translate: Translate | None,
    cameras: dict[str, list[int]],
    fps: float,
    workers: int | None,
    writers: int | None,
    progress: bool,
    report: Report,
) -> Report:

    verdicts = _instruction_verdicts(plans, cfg, translate)
    jobs = [
        (p, pos, partial / "staging" / f"{p.index:03d}" / f"{int(p.episodes.index[pos]):06d}.npz")
        for p in plans
        for pos in range(len(p.episodes.index))
    ]
    todo = [(p.index, pos, path) for p, pos, path in jobs if not path.is_file()]
    _plans.clear()
    _plans.update({p.index: p for p in plans})
    t0 = time.perf_counter()
    for _ in _progress(_stage_all(todo, cfg, workers, plans), len(todo), "staging", progress):
        pass
    staged = time.perf_counter() - t0

    t0 = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    frames = _write(
        partial,
        plans,
        jobs,
        verdicts,
        cameras,
        fps,
        cfg,
        report,
        writers or workers,
        writers is None,
        progress,
    )
    written = time.perf_counter() - t0
    if frames == 0:
        raise ConversionError(
            f"no episode survived cleaning; see {partial / 'dataset' / META_REPORT}"
        )
    os.replace(partial / "dataset", out)
    shutil.rmtree(partial)
    if progress:
        print(report.table())
        print(
            f"wrote {out}: {frames} frames; staging {staged:.1f} s, writing {written:.1f} s "
            f"({frames / max(written + staged, 1e-9):.0f} frames/s)",
            file=sys.stderr,
        )
    return report


# --- planning ---------------------------------------------------------------------------------


def _plan(index: int, source: Source, cfg: CleaningConfig) -> _Plan:
    info = source.check()
    episodes = read_episodes(source.root, info)
    subtasks = _read_subtasks(source, episodes) if source.subtasks else {}
    outlier, median, own = cl.length_outliers(episodes.length, cfg, episodes.tasks)
    return _Plan(index, source, info, episodes, outlier, median, own, subtasks)


def _read_subtasks(source: Source, episodes: Episodes) -> dict[int, list[tuple[int, int, str]]]:
    path = source.root / str(source.subtasks)
    lengths = dict(zip(episodes.index.tolist(), episodes.length.tolist(), strict=True))
    out: dict[int, list[tuple[int, int, str]]] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            ep, a, b, text = (
                int(d["episode_index"]),
                int(d["start"]),
                int(d["end"]),
                str(d["instruction"]),
            )
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise SourceError(
                f"{path}:{n}: expected episode_index, start, end, instruction ({e})"
            ) from e
        if ep not in lengths or not 0 <= a < b <= lengths[ep]:
            raise SourceError(
                f"{path}:{n}: frames [{a}, {b}) outside episode {ep} "
                f"({lengths.get(ep, 'missing')} frames)"
            )
        out.setdefault(ep, []).append((a, b, text))
    for ep, spans in out.items():
        spans.sort()
        for (_, b0, _), (a1, _, _) in zip(spans, spans[1:], strict=False):
            if a1 < b0:
                raise SourceError(f"{path}: overlapping subtasks in episode {ep} at frame {a1}")
    return out


def _camera_layout(plans: list[_Plan]) -> dict[str, list[int]]:
    """UniACT camera name → (H, W, 3), checked equal across sources."""
    layout: dict[str, tuple[list[int], str]] = {}
    for p in plans:
        for key, cam in p.source.cameras.items():
            shape = list(p.info["features"][key]["shape"])
            if cam in layout and layout[cam][0] != shape:
                raise ConversionError(
                    f"camera {cam!r}: {layout[cam][1]} stores {layout[cam][0]}, "
                    f"{p.source.name} stores {shape}; convert them separately or map them "
                    "to different camera names"
                )
            layout.setdefault(cam, (shape, p.source.name))
    return {cam: shape for cam, (shape, _) in sorted(layout.items())}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""


def _fingerprint(
    plans: list[_Plan], cfg: CleaningConfig, cameras: dict[str, list[int]], translate: str
) -> dict[str, Any]:
    """Everything staged and written results depend on: a resume must see the same."""
    return {
        "sources": [
            {
                "name": p.source.name,
                "root": str(p.source.root),
                "embodiment": p.source.embodiment,
                "spec": p.source.spec.to_dict(),
                "action": p.source.action_key,
                "state": p.source.state_key,
                "cameras": dict(p.source.cameras),
                "exclude_cameras": list(p.source.exclude_cameras),
                "lengths": p.episodes.length.tolist(),
                "tasks": _digest(p.source.root / "meta" / "tasks.parquet"),
                "subtasks": _digest(p.source.root / p.source.subtasks) if p.source.subtasks else "",
            }
            for p in plans
        ],
        "cleaning": asdict(cfg),
        "cameras": cameras,
        "translate": translate,
    }


def _claim(partial: Path, fingerprint: dict[str, Any]) -> Any:
    """Creates ``partial`` or checks that it belongs to this same conversion, and locks it
    against a second run; returns the open lock file (the lock lasts until it is closed)."""
    plan_file = partial / "plan.json"
    fingerprint = json.loads(json.dumps(fingerprint))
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
        (partial / "staging").mkdir(parents=True)
        tmp = plan_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(fingerprint, indent=1))
        os.replace(tmp, plan_file)
    lock = open(partial / "lock", "w")  # held for the whole conversion
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        raise ConversionError(f"{partial} is in use by another conversion") from None
    return lock


def _instruction_verdicts(
    plans: list[_Plan], cfg: CleaningConfig, translate: Translate | None
) -> dict[tuple[int, str], cl.InstructionVerdict]:
    out = {}
    for p in plans:
        texts = set(read_tasks(p.source.root).values())
        texts |= {t for spans in p.subtasks.values() for _, _, t in spans}
        for t in sorted(texts):
            out[p.index, t] = cl.check_instruction(t, cfg, translate)
    return out


# --- staging ----------------------------------------------------------------------------------

_readers: dict[Path, EpisodeReader] = {}
# The plans of the running conversion, in this process (the main one, or a worker: set once by
# the pool initializer instead of being pickled with every job).
_plans: dict[int, _Plan] = {}


def _init_worker(plans: list[_Plan], parent: int) -> None:
    _plans.clear()
    _plans.update({p.index: p for p in plans})

    def watch() -> None:
        # A worker whose parent was killed exits instead of finishing work nobody collects.
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _pool(n: int, plans: list[_Plan]) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(
        n, mp_context=get_context("spawn"), initializer=_init_worker, initargs=(plans, os.getpid())
    )


def _reader(plan: _Plan) -> EpisodeReader:
    r = _readers.get(plan.source.root)
    if r is None:
        _readers.clear()
        r = _readers[plan.source.root] = EpisodeReader(plan.source.root, plan.info, plan.episodes)
    return r


def _stage(job: tuple[int, int, Path], cfg: CleaningConfig) -> Path:
    """Converts and checks one episode and writes its staging file (atomically)."""
    plan, pos, path = _plans[job[0]], job[1], job[2]
    s, reader = plan.source, _reader(plan)
    rows = reader.rows(pos, [s.action_key, s.state_key, "timestamp", "task_index"])
    actions, states = fixed_list(rows, s.action_key), fixed_list(rows, s.state_key)
    length = len(actions)
    dropped, details = [], []
    unified = np.zeros((length, 14))
    ustate = np.zeros((length, 14))
    mask = s.spec.mask
    try:
        unified, mask = to_unified(actions, states, s.spec)
        ustate = unified_state(states, s.spec)
        for o in (3, 10):  # no flips of the rotation vector near pi within an episode
            ustate[:, o : o + 3] = rotvec_continuous(ustate[:, o : o + 3])
    except ValueError as e:
        dropped.append(INVALID_VALUES)
        details.append(f"{INVALID_VALUES}: {e}")
    if plan.length_outlier[pos]:
        dropped.append(cl.ABNORMAL_LENGTH)
        among = "its task's" if plan.length_own_task[pos] else "the dataset's"
        med = plan.length_median[pos]
        details.append(f"{cl.ABNORMAL_LENGTH}: {length} frames, {among} median {med:g}")
    if not dropped and (why := cl.jump(unified, ustate, mask, cfg)) is not None:
        dropped.append(cl.ACTION_JUMP)
        details.append(f"{cl.ACTION_JUMP}: {why}")
    fps = float(plan.info["fps"])
    stamps = fixed_list(rows, "timestamp")[:, 0]
    why = cl.timestamp_problem(stamps, fps, length, plan.episodes.video_seconds(pos), cfg)
    if why is not None:
        dropped.append(cl.TIMESTAMP_MISMATCH)
        details.append(f"{cl.TIMESTAMP_MISMATCH}: {why}")
    if not dropped:
        at = cl.sample_positions(length, cfg)
        for key in s.cameras:
            found = cl.check_frames(reader.images(pos, key, at), cfg)
            if found is not None:
                dropped.append(found[0])
                details.append(f"{found[0]}: {key}: {found[1]}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(
        tmp,
        unified=unified,
        state=ustate,
        native=states,
        mask=mask,
        task_index=fixed_list(rows, "task_index", np.int64)[:, 0],
        verdict=np.array(json.dumps({"dropped": dropped, "details": details})),
    )
    os.replace(tmp, path)
    return path


def _stage_chunk(jobs: list[tuple[int, int, Path]], cfg: CleaningConfig) -> int:
    for job in jobs:
        _stage(job, cfg)
    return len(jobs)


def _stage_all(
    jobs: list[tuple[int, int, Path]], cfg: CleaningConfig, workers: int | None, plans: list[_Plan]
) -> Iterator[int]:
    """Stages ``jobs``, yielding once per episode done."""
    workers = workers or os.cpu_count() or 1
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            _stage(job, cfg)
            yield 1
        return
    # Consecutive episodes share data files, so each process gets runs of them. Spawned
    # processes import no torch and inherit no rayon pool.
    size = max(1, min(32, len(jobs) // (4 * workers)))
    chunks = [jobs[i : i + size] for i in range(0, len(jobs), size)]
    with _pool(workers, plans) as pool:
        for n in pool.map(_stage_chunk, chunks, [cfg] * len(chunks)):
            yield from [1] * n


# --- writing ----------------------------------------------------------------------------------


def _features(cameras: dict[str, list[int]], native_dim: int) -> dict[str, dict[str, Any]]:
    feats: dict[str, dict[str, Any]] = {
        ACTION: {"dtype": "float64", "shape": (14,), "names": None},
        STATE: {"dtype": "float64", "shape": (14,), "names": None},
        NATIVE_STATE: {"dtype": "float32", "shape": (native_dim,), "names": None},
        ACTION_MASK: {"dtype": "bool", "shape": (14,), "names": None},
        CAMERA_MASK: {
            "dtype": "bool",
            "shape": (max(1, len(cameras)),),
            "names": list(cameras) or None,
        },
        DATASET_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
        EMBODIMENT_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
        SOURCE_EPISODE: {"dtype": "int64", "shape": (1,), "names": None},
        SUBTASK_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
    }
    for cam, shape in cameras.items():
        feats[IMAGE_PREFIX + cam] = {
            "dtype": "image",
            "shape": tuple(shape),
            "names": ["height", "width", "channel"],
        }
    return feats


@dataclass(frozen=True)
class _Episode:
    """One kept episode, ready for the writer (picklable)."""

    plan_index: int
    pos: int
    staged: Path
    instruction: dict[int, str]  # source task_index -> cleaned instruction
    subtask: np.ndarray  # (T,) int64, -1 where none
    embodiment: int


def _decide(
    plans: list[_Plan],
    jobs: list[tuple[_Plan, int, Path]],
    verdicts: dict[tuple[int, str], cl.InstructionVerdict],
    report: Report,
    stats: GroupStats,
) -> tuple[list[_Episode], list[str]]:
    """Merges staging and instruction verdicts into the report; returns the kept episodes in
    order and the subtask instruction table."""
    embodiments = sorted({p.source.embodiment for p in plans})
    subtask_table: dict[str, int] = {}
    kept = []
    for plan, pos, path in jobs:
        s = plan.source
        ep = int(plan.episodes.index[pos])
        with np.load(path) as z:
            unified, ustate, mask = z["unified"], z["state"], z["mask"]
            task_index = z["task_index"]
            verdict = json.loads(str(z["verdict"]))
        tasks = read_tasks_cached(s.root)
        unknown = set(task_index.tolist()) - set(tasks)
        if unknown:
            raise DatasetFormatError(
                f"{s.root}: episode {ep} uses task_index {min(unknown)}, which "
                "meta/tasks.parquet does not list"
            )
        dropped, details = list(verdict["dropped"]), list(verdict["details"])
        excluded = any(k in plan.info["features"] for k in s.exclude_cameras)
        refined = [cl.EXCLUDED_CAMERA] if excluded else []
        for ti in sorted(set(task_index.tolist())):
            v = verdicts[plan.index, tasks[ti]]
            dropped += v.dropped
            refined += v.refined
            if v.dropped:
                details.append(f"{v.dropped[0]}: {v.detail}")
        sub = np.full(len(unified), -1, dtype=np.int64)
        for a, b, text in plan.subtasks.get(ep, []):
            v = verdicts[plan.index, text]
            if v.text is None:
                refined.append(cl.SUBTASK_DROPPED)
                details.append(
                    f"{cl.SUBTASK_DROPPED}: frames [{a}, {b}): {v.dropped[0]} {v.detail}"
                )
                continue
            if not dropped:
                sub[a:b] = subtask_table.setdefault(v.text, len(subtask_table))
        report.add(s.name, ep, len(unified), dropped, refined, details)
        if dropped:
            continue
        stats.add(s.name, s.embodiment, unified, ustate, mask)
        instruction = {
            int(ti): str(verdicts[plan.index, tasks[int(ti)]].text)
            for ti in set(task_index.tolist())
        }
        kept.append(
            _Episode(plan.index, pos, path, instruction, sub, embodiments.index(s.embodiment))
        )
    return kept, list(subtask_table)


def _write_episodes(
    root: Path, repo_id: str, episodes: list[_Episode], cameras: dict[str, list[int]], fps: float
) -> int:
    """Writes ``episodes`` with lerobot's writer into a new dataset at ``root``; returns the
    number of frames."""
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()
    if root.exists():
        shutil.rmtree(root)
    native_dim = max(p.source.spec.state_dim for p in _plans.values())
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=int(round(fps)),
        features=_features(cameras, native_dim),
        root=root,
        use_videos=False,
        image_writer_threads=4 if cameras else 0,
    )
    blank = {cam: np.zeros(shape, dtype=np.uint8) for cam, shape in cameras.items()}
    frames = 0
    for e in episodes:
        plan = _plans[e.plan_index]
        with np.load(e.staged) as z:
            unified, ustate, mask, task_index = z["unified"], z["state"], z["mask"], z["task_index"]
            if "native" not in z:
                raise RuntimeError(
                    f"{e.staged}: a staging file from an older abot without the native state; "
                    "delete the .partial folder and convert again"
                )
            native = np.zeros((len(unified), native_dim), dtype=np.float32)
            native[:, : z["native"].shape[1]] = z["native"]
        length = len(unified)
        reader = _reader(plan)
        images = {
            cam: reader.images(e.pos, key, np.arange(length))
            for key, cam in plan.source.cameras.items()
        }
        cam_mask = np.array([cam in images for cam in cameras] or [False])
        ep = int(plan.episodes.index[e.pos])
        for t in range(length):
            frame: dict[str, Any] = {
                ACTION: unified[t],
                STATE: ustate[t],
                NATIVE_STATE: native[t],
                ACTION_MASK: mask,
                CAMERA_MASK: cam_mask,
                DATASET_INDEX: np.array([e.plan_index]),
                EMBODIMENT_INDEX: np.array([e.embodiment]),
                SOURCE_EPISODE: np.array([ep]),
                SUBTASK_INDEX: e.subtask[t : t + 1],
                "task": e.instruction[int(task_index[t])],
            }
            for cam in cameras:
                frame[IMAGE_PREFIX + cam] = images[cam][t] if cam in images else blank[cam]
            ds.add_frame(frame)
        with quiet_writer():
            ds.save_episode()
        frames += length
    ds.finalize()
    return frames


def _write_shard(args: tuple[Path, str, list[_Episode], dict[str, list[int]], float]) -> int:
    """A shard writer process: writes its episodes next to the shard's folder, then renames
    it into place (a shard folder is always complete)."""
    root, rest = args[0], args[1:]
    tmp = root.with_name(root.name + ".tmp")
    frames = _write_episodes(tmp, *rest)
    os.replace(tmp, root)
    return frames


def _shard_ranges(episodes: list[_Episode], shards: int) -> list[tuple[int, int]]:
    """Contiguous [start, stop) ranges of the episode list with about equal frame counts."""
    sizes = np.array([len(e.subtask) for e in episodes])
    cut = np.searchsorted(np.cumsum(sizes), np.arange(1, shards) * sizes.sum() / shards)
    bounds = np.unique(np.concatenate([[0], cut, [len(episodes)]]))
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def _write(
    partial: Path,
    plans: list[_Plan],
    jobs: list[tuple[_Plan, int, Path]],
    verdicts: dict[tuple[int, str], cl.InstructionVerdict],
    cameras: dict[str, list[int]],
    fps: float,
    cfg: CleaningConfig,
    report: Report,
    writers: int,
    heuristic: bool,
    progress: bool,
) -> int:
    stats = GroupStats()
    kept, subtasks = _decide(plans, jobs, verdicts, report, stats)
    root = partial / "dataset"
    repo_id = f"abot/{partial.name.removesuffix('.partial')}"
    frames = sum(len(e.subtask) for e in kept)
    # Parallel writers pay a torch import each; they are worth it from a few thousand frames.
    shards = min(writers, max(1, frames // FRAMES_PER_WRITER)) if heuristic else writers
    shards = max(1, min(shards, len(kept)))
    if kept and shards == 1:
        _write_episodes(root, repo_id, kept, cameras, fps)
    elif kept:
        _write_sharded(partial, root, repo_id, kept, cameras, fps, shards, progress)
    if kept:
        embodiments = sorted({p.source.embodiment for p in plans})
        meta = {
            "format": "uniact-1",
            "fps": fps,
            "datasets": [
                {
                    "index": p.index,
                    "name": p.source.name,
                    "embodiment": p.source.embodiment,
                    "root": str(p.source.root),
                    "fps": float(p.info["fps"]),
                    "spec": p.source.spec.to_dict(),
                    "cameras": dict(p.source.cameras),
                    "exclude_cameras": list(p.source.exclude_cameras),
                }
                for p in plans
            ],
            "embodiments": embodiments,
            "cameras": list(cameras),
            "subtasks": subtasks,
            "cleaning": asdict(cfg),
        }
        (root / META_SOURCES).write_text(json.dumps(meta, indent=1))
        stats.save(root / META_STATS)
    else:
        root.mkdir(parents=True, exist_ok=True)
        (root / "meta").mkdir(exist_ok=True)
    report.save(root / META_REPORT)
    return frames


def _write_sharded(
    partial: Path,
    root: Path,
    repo_id: str,
    kept: list[_Episode],
    cameras: dict[str, list[int]],
    fps: float,
    shards: int,
    progress: bool,
) -> None:
    """Writes contiguous shards in parallel processes, then joins them with lerobot's own
    aggregation. Finished shards survive a kill; the shard layout is fixed at the first try."""
    from lerobot.datasets.aggregate import aggregate_datasets

    layout_file = partial / "shards.json"
    if layout_file.is_file():
        ranges = [tuple(r) for r in json.loads(layout_file.read_text())]
    else:
        ranges = _shard_ranges(kept, shards)
        layout_file.write_text(json.dumps(ranges))
    dirs = [partial / "shards" / f"{k:03d}" for k in range(len(ranges))]
    dirs[0].parent.mkdir(exist_ok=True)
    todo = [
        (d, f"{repo_id}-shard{k}", kept[a:b], cameras, fps)
        for k, (d, (a, b)) in enumerate(zip(dirs, ranges, strict=True))
        if not d.is_dir()
    ]
    if todo:
        with _pool(len(todo), list(_plans.values())) as pool:
            for _ in _progress(pool.map(_write_shard, todo), len(todo), "writing shards", progress):
                pass
    if root.exists():
        shutil.rmtree(root)
    with quiet_writer():
        aggregate_datasets(
            [f"{repo_id}-shard{k}" for k in range(len(dirs))], repo_id, roots=dirs, aggr_root=root
        )


_task_cache: dict[Path, dict[int, str]] = {}


def read_tasks_cached(root: Path) -> dict[int, str]:
    if root not in _task_cache:
        _task_cache[root] = read_tasks(root)
    return _task_cache[root]


def _progress(it: Iterator[Any], total: int, what: str, show: bool) -> Iterator[Any]:
    if not show:
        yield from it
        return
    from tqdm import tqdm

    yield from tqdm(it, total=total, desc=what, unit="ep", file=sys.stderr)
