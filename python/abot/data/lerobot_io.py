"""Reading LeRobot v3.0 dataset roots with pyarrow, and lerobot's own writer.

Reads go straight to the parquet files (one pass per column, no per-item Python work); lerobot
itself is imported only to write datasets and in the parity tests, lazily, because it pulls in
torch.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

# lerobot asks the hub for anything it cannot find locally; nothing here may go online.
os.environ.setdefault("HF_HUB_OFFLINE", "1")


@contextmanager
def quiet_writer() -> Iterator[None]:
    """Silences two harmless warnings that lerobot's writer raises on every episode (and that
    ``filterwarnings = error`` would turn into failures)."""
    with warnings.catch_warnings():
        # lerobot's own per-episode stats histogram boolean columns as uint8.
        warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
        # datasets encodes lerobot's (1,)-shaped int columns through int(array([x])).
        warnings.filterwarnings(
            "ignore", "Conversion of an array with ndim > 0", DeprecationWarning
        )
        yield


class DatasetFormatError(ValueError):
    """A dataset root that is not a readable LeRobot v3.0 dataset (the message says why)."""


def conversion_command(root: Path) -> str:
    """The offline command that converts a LeRobot v2.x root in place to v3.0."""
    root = root.resolve()
    return (
        "python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 "
        f"--repo-id={root.name} --root={root.parent} --push-to-hub=false"
    )


def read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json`` of a v3.0 root.

    Raises:
        DatasetFormatError: no info.json, unreadable JSON, or a v2.x dataset (with the exact
            offline conversion command).
    """
    path = root / "meta" / "info.json"
    if not root.is_dir():
        raise DatasetFormatError(f"{root}: no such folder")
    if not path.is_file():
        raise DatasetFormatError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    try:
        info: dict[str, Any] = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetFormatError(f"{path}: unreadable ({e})") from e
    version = str(info.get("codebase_version", ""))
    if version.startswith(("v1", "v2")) or (root / "meta" / "episodes.jsonl").is_file():
        raise DatasetFormatError(
            f"{root}: LeRobot {version or 'v2.x'} dataset; only v3.0 is read. Convert it offline "
            f"(it rewrites the root, so copy it first if you need the original):\n  "
            f"{conversion_command(root)}"
        )
    if version != "v3.0":
        raise DatasetFormatError(f"{root}: codebase_version {version!r}, expected 'v3.0'")
    return info


def _read(path: Path, columns: list[str] | None = None) -> pa.Table:
    """A parquet file's columns (``ParquetFile``: ``read_table`` would import pyarrow.dataset,
    a quarter of a second)."""
    with pq.ParquetFile(path) as f:
        return f.read(columns=columns)


def _files(root: Path, sub: str) -> list[Path]:
    files = sorted((root / sub).glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetFormatError(f"{root}: no parquet files under {sub}/")
    return files


def read_columns(root: Path, columns: list[str]) -> pa.Table:
    """The given columns of every frame, in global ``index`` order (all data files)."""
    cols = list(dict.fromkeys([*columns, "index"]))
    try:
        table = pa.concat_tables(_read(f, cols) for f in _files(root, "data"))
    except (pa.ArrowInvalid, KeyError) as e:
        raise DatasetFormatError(f"{root}: cannot read columns {columns}: {e}") from e
    order = pc.sort_indices(table["index"])
    return table.take(order)


def fixed_list(table: pa.Table, column: str, dtype: type = np.float64) -> np.ndarray:
    """A list column of equal-length rows as an (N, width) array (scalars as (N, 1)).

    lerobot writes fixed-size lists; its aggregation rewrites them as plain lists.
    """
    col = table[column]
    col = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
    n = len(col)
    if pa.types.is_fixed_size_list(col.type):
        values = col.flatten().to_numpy(zero_copy_only=False)
        return np.asarray(values, dtype=dtype).reshape(n, col.type.list_size)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if n and (lengths != lengths[0]).any():
            i = int(np.flatnonzero(lengths != lengths[0])[0])
            raise DatasetFormatError(
                f"column {column!r}: row {i} has {lengths[i]} values, row 0 has {lengths[0]}"
            )
        values = col.flatten().to_numpy(zero_copy_only=False)
        return np.asarray(values, dtype=dtype).reshape(n, int(lengths[0]) if n else 0)
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=dtype).reshape(n, 1)


@dataclass(frozen=True)
class Episodes:
    """Per-episode metadata in episode order."""

    index: np.ndarray  # (E,) int64
    start: np.ndarray  # (E,) int64, global frame index of the first frame
    length: np.ndarray  # (E,) int64
    data_file: list[Path]  # the parquet file holding each episode's rows
    # Per video key: each episode's file, its (chunk, file) index and [from, to) seconds.
    video_file: dict[str, list[Path]]
    video_index: dict[str, np.ndarray]  # (E, 2) int64
    video_span: dict[str, np.ndarray]  # (E, 2)
    # Each episode's task texts (meta/episodes' optional ``tasks`` column), else None.
    tasks: list[tuple[str, ...]] | None = None

    def video_seconds(self, pos: int) -> dict[str, float]:
        """Durations of episode ``pos``'s video segments per key."""
        return {k: float(v[pos, 1] - v[pos, 0]) for k, v in self.video_span.items()}


def read_episodes(root: Path, info: dict[str, Any]) -> Episodes:
    """The episode table of ``meta/episodes``.

    Raises:
        DatasetFormatError: unreadable files or a missing column (named).
    """
    files = _files(root, "meta/episodes")
    try:
        # Not lerobot's per-episode statistics (most of the columns).
        names = [n for n in pq.read_schema(files[0]).names if not n.startswith("stats/")]
        table = pa.concat_tables(_read(f, names) for f in files)
    except (OSError, pa.ArrowInvalid, KeyError) as e:
        raise DatasetFormatError(f"{root}: unreadable meta/episodes ({e})") from e
    cols = table.to_pydict()

    def col(name: str) -> list[Any]:
        if name not in cols:
            raise DatasetFormatError(f"{root}: meta/episodes has no column {name!r}")
        return cols[name]

    order = np.argsort(np.asarray(col("episode_index")), kind="stable")
    cols = {k: [v[i] for i in order] for k, v in cols.items()}

    def path(template: str, chunk: list[int], file: list[int], **kw: str) -> list[Path]:
        return [
            root / template.format(chunk_index=c, file_index=f, **kw)
            for c, f in zip(chunk, file, strict=True)
        ]

    video_file, video_index, video_span = {}, {}, {}
    for key, feat in info["features"].items():
        if feat.get("dtype") == "video":
            v = f"videos/{key}/"
            chunk, file = col(v + "chunk_index"), col(v + "file_index")
            video_file[key] = path(info["video_path"], chunk, file, video_key=key)
            video_index[key] = np.column_stack([chunk, file]).astype(np.int64).reshape(-1, 2)
            span = np.column_stack([col(v + "from_timestamp"), col(v + "to_timestamp")])
            video_span[key] = span.astype(np.float64).reshape(-1, 2)
    start = np.asarray(col("dataset_from_index"), dtype=np.int64)
    return Episodes(
        index=np.asarray(col("episode_index"), dtype=np.int64),
        start=start,
        length=np.asarray(col("dataset_to_index"), dtype=np.int64) - start,
        data_file=path(info["data_path"], col("data/chunk_index"), col("data/file_index")),
        video_file=video_file,
        video_index=video_index,
        video_span=video_span,
        tasks=[tuple(t or ()) for t in cols["tasks"]] if "tasks" in cols else None,
    )


class EpisodeReader:
    """Reads one episode's rows at a time, for the episodes at positions ``[first, stop)``.

    Of the current data file only the row groups that can hold those episodes' frames are read
    (by the ``index`` column's statistics: lerobot's writer makes one row group per episode),
    each column once, kept in memory while episodes are read in order.
    """

    def __init__(
        self,
        root: Path,
        info: dict[str, Any],
        episodes: Episodes,
        first: int = 0,
        stop: int | None = None,
    ) -> None:
        from abot.data.video import VideoFrames

        self.root, self.info, self.episodes = root, info, episodes
        self.first, self.stop = first, len(episodes.index) if stop is None else stop
        self.videos = VideoFrames()
        self._path: Path | None = None
        self._file: pq.ParquetFile | None = None  # opened once: its footer lists every episode
        self._groups: list[int] | None = None
        self._columns: dict[str, pa.Array] = {}
        self._rows: dict[int, np.ndarray] = {}  # episode index -> row positions in frame order

    def close(self) -> None:
        """Closes the open data file and video decoders."""
        if self._file is not None:
            self._file.close()
        self._path = self._file = None
        self.videos.close()

    def _load(self, path: Path, columns: list[str]) -> None:
        if path != self._path:
            if self._file is not None:
                self._file.close()
            try:
                self._file = pq.ParquetFile(path)
            except (OSError, pa.ArrowInvalid) as err:
                raise DatasetFormatError(f"{path}: unreadable parquet file ({err})") from err
            self._path, self._columns = path, {}
            self._groups = self._row_groups(path)
            ids = self._read(path, ["episode_index", "frame_index"])
            ep = fixed_list(ids, "episode_index", np.int64)[:, 0]
            order = np.lexsort((fixed_list(ids, "frame_index", np.int64)[:, 0], ep))
            bounds = np.flatnonzero(np.diff(ep[order])) + 1
            self._rows = {int(ep[g[0]]): g for g in np.split(order, bounds) if len(g)}
        missing = [c for c in columns if c not in self._columns]
        if missing:
            table = self._read(path, missing)
            self._columns.update({c: table[c].combine_chunks() for c in missing})

    def _row_groups(self, path: Path) -> list[int] | None:
        """The row groups of ``path`` whose ``index`` range meets this reader's episodes in it
        (None: all, when the statistics are missing)."""
        e = self.episodes
        mine = [p for p in range(self.first, self.stop) if e.data_file[p] == path]
        lo = min(int(e.start[p]) for p in mine)
        hi = max(int(e.start[p] + e.length[p]) for p in mine)
        assert self._file is not None
        meta = self._file.metadata
        if "index" not in meta.schema.names:
            raise DatasetFormatError(f"{path}: no 'index' column")
        col = meta.schema.names.index("index")
        groups = []
        for g in range(meta.num_row_groups):
            st = meta.row_group(g).column(col).statistics
            if st is None or not st.has_min_max:
                return None
            if st.max >= lo and st.min < hi:
                groups.append(g)
        return groups

    def _read(self, path: Path, columns: list[str]) -> pa.Table:
        try:
            assert self._file is not None
            if self._groups is None:
                return self._file.read(columns=columns)
            return self._file.read_row_groups(self._groups, columns=columns)
        except (OSError, pa.ArrowInvalid, KeyError) as e:
            raise DatasetFormatError(f"{path}: cannot read columns {columns}: {e}") from e

    def rows(self, pos: int, columns: list[str]) -> pa.Table:
        """The given columns of episode ``pos`` (its position in ``episodes``), in frame order."""
        if not self.first <= pos < self.stop:
            raise IndexError(f"episode position {pos} outside [{self.first}, {self.stop})")
        path = self.episodes.data_file[pos]
        self._load(path, columns)
        ep = int(self.episodes.index[pos])
        rows = self._rows.get(ep, np.zeros(0, dtype=np.int64))
        if len(rows) != self.episodes.length[pos]:
            raise DatasetFormatError(
                f"{path}: episode {ep} has {len(rows)} rows, meta/episodes says "
                f"{self.episodes.length[pos]}"
            )
        if len(rows) and rows[-1] - rows[0] == len(rows) - 1 and (np.diff(rows) == 1).all():
            return pa.table({c: self._columns[c].slice(rows[0], len(rows)) for c in columns})
        take = pa.array(rows)
        return pa.table({c: self._columns[c].take(take) for c in columns})

    def images(
        self, pos: int, key: str, frames: np.ndarray, exact: bool = True
    ) -> list[np.ndarray]:
        """Frames ``frames`` (positions within the episode) of camera ``key`` as (H, W, 3)
        uint8 arrays, from PNG bytes in the parquet rows or from the episode's video segment.
        ``exact=False`` lets a video frame be the episode's nearest keyframe at or before it
        (a sample, decoded alone: :meth:`abot.data.video.VideoFrames.near`).

        Raises:
            DatasetFormatError: a frame that cannot be decoded (or is missing from the video).
        """
        if self.info["features"][key]["dtype"] != "video":
            col = self.rows(pos, [key])[key].combine_chunks()
            data = col.field("bytes")
            return [decode_png(data[int(i)].as_py()) for i in frames]
        from abot.data.video import VideoError

        stamps = fixed_list(self.rows(pos, ["timestamp"]), "timestamp")[:, 0]
        t0 = float(self.episodes.video_span[key][pos, 0])
        path = self.episodes.video_file[key][pos]
        try:
            if exact:
                return self.videos.frames(path, t0 + stamps[frames])
            return self.videos.near(path, t0 + stamps[frames], t0 + stamps[0])
        except VideoError as e:
            raise DatasetFormatError(f"episode {self.episodes.index[pos]} of {key}: {e}") from e


def decode_png(data: bytes) -> np.ndarray:
    """An (H, W, 3) uint8 array from encoded image bytes."""
    import io

    from PIL import Image

    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert("RGB"))


def read_tasks(root: Path) -> dict[int, str]:
    """task_index → task text, from ``meta/tasks.parquet``."""
    try:
        table = _read(root / "meta" / "tasks.parquet")
    except (OSError, pa.ArrowInvalid) as e:
        raise DatasetFormatError(f"{root}: unreadable meta/tasks.parquet ({e})") from e
    if "task_index" not in table.column_names:
        raise DatasetFormatError(f"{root}: meta/tasks.parquet has no task_index column")
    names = table.column_names
    # lerobot stores the task text as the pandas index column.
    text_col = next((n for n in names if n not in ("task_index",)), None)
    if text_col is None:
        raise DatasetFormatError(f"{root}: meta/tasks.parquet has no task text column")
    return dict(
        zip(table["task_index"].to_pylist(), map(str, table[text_col].to_pylist()), strict=True)
    )
