"""The plan of a conversion: every source checked and read once, and the work cut into tasks.

Planning reads only metadata (``info.json``, ``meta/episodes``, ``meta/tasks.parquet``, the
subtask file) and decides what does not need the frames: which episodes have an abnormal
length, and the tasks — contiguous episode ranges of one source — that the engine runs. A plan
is picklable; its :func:`fingerprint` is what a resumed conversion must match. The instructions'
verdicts (:func:`check_instructions`) are applied when the parts are put together, so that
loading the language models overlaps the tasks.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from abot.data import cleaning as cl
from abot.data.cleaning import CleaningConfig, InstructionVerdict, Translate
from abot.data.lerobot_io import DatasetFormatError, Episodes, read_episodes, read_tasks
from abot.data.source import Source, SourceError
from abot.data.video import CODECS

# Episodes per task by default: small enough to spread a 200-episode source over the cores and
# to lose little to a kill, large enough that per-task overheads stay small.
EPISODES_PER_TASK = 64


@dataclass(frozen=True)
class Camera:
    """One kept camera of a source."""

    key: str  # the source's column
    name: str  # the UniACT camera name
    feature: dict[str, Any]  # the source's feature entry (dtype, shape, names, video info)

    @property
    def video(self) -> bool:
        return self.feature["dtype"] == "video"


@dataclass(frozen=True)
class Reencode:
    """Decode every kept frame, resize it to ``size`` x ``size`` and encode it again."""

    size: int
    codec: str = "av1"

    def __post_init__(self) -> None:
        if self.size < 16 or self.size % 2:
            raise ValueError(f"reencode size must be even and >= 16, got {self.size}")
        if self.codec not in CODECS:
            raise ValueError(f"reencode codec must be one of {sorted(CODECS)}, got {self.codec!r}")


@dataclass(frozen=True)
class SourcePlan:
    """What the tasks of one source need (no open files)."""

    index: int
    source: Source
    info: dict[str, Any]
    episodes: Episodes
    length_outlier: np.ndarray  # (E,) bool
    length_median: np.ndarray  # (E,) the median length each episode was judged against
    length_own_task: np.ndarray  # (E,) bool: that median is its task's, not the dataset's
    subtasks: dict[int, list[tuple[int, int, str]]]  # episode -> [start, end) spans
    task_text: dict[int, str]  # the source's task_index -> raw instruction
    cameras: tuple[Camera, ...]

    @property
    def fps(self) -> float:
        return float(self.info["fps"])


@dataclass(frozen=True)
class Plan:
    """A whole conversion; task ``rank`` is ``tasks[rank]`` = (source, first, stop) positions."""

    sources: tuple[SourcePlan, ...]
    cfg: CleaningConfig
    reencode: Reencode | None
    tasks: tuple[tuple[int, int, int], ...]
    translate: str  # the translate hook's name ("" for none)


def make_plan(
    sources: Sequence[Source],
    cfg: CleaningConfig,
    translate: Translate | None = None,
    reencode: Reencode | None = None,
    episodes_per_task: int = EPISODES_PER_TASK,
) -> Plan:
    """Checks and reads every source and plans the conversion.

    Raises:
        SourceError: sources that cannot be converted, all named at once, each with its reason
            code (``missing_source``, ``unreadable_source`` or ``ambiguous_spec``); nothing is
            written.
    """
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    plans, refused = [], []
    for i, s in enumerate(sources):
        try:
            plans.append(_source_plan(i, s, cfg))
        except (SourceError, DatasetFormatError) as e:
            refused.append(f"  {s.name}: {_reason(s, e)}: {e}")
    if refused:
        raise SourceError("refused (nothing was written):\n" + "\n".join(refused))
    tasks = []
    for p in plans:
        n = len(p.episodes.index)
        for chunk in np.array_split(np.arange(n), max(1, math.ceil(n / episodes_per_task))):
            if len(chunk):
                tasks.append((p.index, int(chunk[0]), int(chunk[-1]) + 1))
    hook = "" if translate is None else getattr(translate, "__qualname__", repr(translate))
    return Plan(tuple(plans), cfg, reencode, tuple(tasks), hook)


def instructions(plan: Plan) -> list[tuple[int, str]]:
    """Every instruction and subtask text, as (source index, raw text)."""
    out = []
    for p in plan.sources:
        texts = set(p.task_text.values()) | {t for v in p.subtasks.values() for _, _, t in v}
        out += [(p.index, t) for t in sorted(texts)]
    return out


def check_instructions(
    plan: Plan, translate: Translate | None = None
) -> dict[tuple[int, str], InstructionVerdict]:
    """The verdict on every instruction and subtask text, keyed by (source index, raw text)."""
    return {k: cl.check_instruction(k[1], plan.cfg, translate) for k in instructions(plan)}


def _reason(source: Source, error: Exception) -> str:
    if not (source.root / "meta" / "info.json").is_file():
        return cl.MISSING_SOURCE
    return cl.UNREADABLE_SOURCE if isinstance(error, DatasetFormatError) else cl.AMBIGUOUS_SPEC


def _source_plan(index: int, source: Source, cfg: CleaningConfig) -> SourcePlan:
    info = source.check()
    episodes = read_episodes(source.root, info)
    subtasks = _read_subtasks(source, episodes) if source.subtasks else {}
    outlier, median, own = cl.length_outliers(episodes.length, cfg, episodes.tasks)
    feats = info["features"]
    cameras = tuple(Camera(k, name, dict(feats[k])) for k, name in source.cameras.items())
    return SourcePlan(
        index,
        source,
        info,
        episodes,
        outlier,
        median,
        own,
        subtasks,
        read_tasks(source.root),
        cameras,
    )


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


def _digest(*paths: Path) -> str:
    h = hashlib.sha256()
    for path in paths:
        h.update(path.read_bytes() if path.is_file() else b"")
    return h.hexdigest()


def fingerprint(plan: Plan) -> dict[str, Any]:
    """Everything a conversion's results depend on: a resumed one must see the same."""
    return json.loads(
        json.dumps(
            {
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
                        "meta": _digest(
                            p.source.root / "meta" / "info.json",
                            p.source.root / "meta" / "tasks.parquet",
                            *sorted((p.source.root / "meta" / "episodes").rglob("*.parquet")),
                        ),
                        "subtasks": (
                            _digest(p.source.root / p.source.subtasks) if p.source.subtasks else ""
                        ),
                    }
                    for p in plan.sources
                ],
                "cleaning": asdict(plan.cfg),
                "reencode": asdict(plan.reencode) if plan.reencode else None,
                "tasks": [list(t) for t in plan.tasks],
                "translate": plan.translate,
            }
        )
    )
