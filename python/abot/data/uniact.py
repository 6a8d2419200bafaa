"""The UniACT format: one LeRobot v3.0 dataset per source (its *member*), plus the mix's meta.

::

    OUT/
      meta/abot_sources.json          the mix: its datasets (name, path, embodiment, fps, spec,
                                      cameras), embodiments, camera names, subtasks, cleaning
      meta/abot_stats.json            NormStats per dataset, per embodiment and overall
      meta/abot_cleaning_report.json  kept / dropped / refined, per dataset and per episode
      datasets/<name>/                a LeRobot v3.0 dataset (``LeRobotDataset`` loads it)

A member keeps its source's fps, cameras and encoded streams: videos are the source's mp4 files
(hard links or copies, the episodes' segment timestamps carried over), PNG images the source's
bytes. :class:`MemberWriter` writes a member directly with pyarrow in lerobot's layout.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from abot.keys import (
    ACTION,
    ACTION_MASK,
    IMAGE_PREFIX,
    META_SOURCES,
    NATIVE_STATE,
    SOURCE_EPISODE,
    STATE,
    SUBTASK_INDEX,
)
from abot_core.codec import UNIFIED_DIM

FORMAT = "uniact-2"
# lerobot's layout and defaults (the column keys and meta files are in abot.keys).
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
_ARROW = {"float64": pa.float64(), "float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def read_mix(root: str | Path) -> dict[str, Any]:
    """``meta/abot_sources.json`` of a UniACT dataset.

    Raises:
        FileNotFoundError: not a UniACT dataset.
        ValueError: a dataset written by an older abot (a single LeRobot dataset).
    """
    path = Path(root) / META_SOURCES
    if not path.is_file():
        raise FileNotFoundError(f"{root}: no {META_SOURCES}; not a UniACT dataset")
    meta: dict[str, Any] = json.loads(path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(
            f"{root}: UniACT format {meta.get('format')!r}, this abot reads {FORMAT!r}; "
            "convert the sources again"
        )
    return meta


def member_features(
    native_dim: int, cameras: dict[str, dict[str, Any]]
) -> dict[str, dict[str, Any]]:
    """lerobot's ``features`` of a member. ``cameras``: UniACT name → the feature entry
    (dtype "video" or "image", shape, and for videos lerobot's ``info``)."""

    def vec(dtype: str, n: int) -> dict[str, Any]:
        return {"dtype": dtype, "shape": [n], "names": None}

    feats = {
        ACTION: vec("float64", UNIFIED_DIM),
        STATE: vec("float64", UNIFIED_DIM),
        NATIVE_STATE: vec("float32", native_dim),
        ACTION_MASK: vec("bool", UNIFIED_DIM),
        SOURCE_EPISODE: vec("int64", 1),
        SUBTASK_INDEX: vec("int64", 1),
        **{IMAGE_PREFIX + c: f for c, f in cameras.items()},
        "timestamp": vec("float32", 1),
        "frame_index": vec("int64", 1),
        "episode_index": vec("int64", 1),
        "index": vec("int64", 1),
        "task_index": vec("int64", 1),
    }
    return feats


def arrow_schema(features: dict[str, dict[str, Any]]) -> pa.Schema:
    """The data files' schema for ``features`` (video features have no column), with the
    ``huggingface`` metadata that ``datasets`` reads the feature types from."""
    fields = []
    hf: dict[str, dict[str, Any]] = {}
    for key, f in features.items():
        if f["dtype"] == "video":
            continue
        if f["dtype"] == "image":
            fields.append(pa.field(key, IMAGE_TYPE))
            hf[key] = {"_type": "Image"}
        elif list(f["shape"]) == [1]:
            fields.append(pa.field(key, _ARROW[f["dtype"]]))
            hf[key] = {"dtype": f["dtype"], "_type": "Value"}
        else:
            n = int(f["shape"][0])
            fields.append(pa.field(key, pa.list_(_ARROW[f["dtype"]], n)))
            hf[key] = {
                "feature": {"dtype": f["dtype"], "_type": "Value"},
                "length": n,
                "_type": "List",
            }
    meta = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}
    return pa.schema(fields, metadata=meta)


def fixed(values: np.ndarray, dtype: pa.DataType) -> pa.Array:
    """(N, W) values as a fixed-size list column."""
    values = np.ascontiguousarray(values)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.ravel(), dtype), values.shape[1])


class MemberWriter:
    """Writes one member dataset at ``root`` from tables of whole episodes, in order.

    Each :meth:`add` gets rows in the data schema except ``episode_index`` and ``index``, which
    are numbered here (episodes 0, 1, ... in the order added). Data files roll over at
    ``file_mb`` of uncompressed data, between episodes, as lerobot's writer does.
    """

    def __init__(
        self,
        root: Path,
        features: dict[str, dict[str, Any]],
        fps: float,
        robot_type: str | None,
        file_mb: float = DATA_FILE_MB,
    ) -> None:
        self.root, self.features, self.fps = root, features, fps
        self.robot_type, self.file_mb = robot_type, file_mb
        self.schema = arrow_schema(features)
        self.episodes: list[dict[str, Any]] = []
        self.frames = 0
        self._file = -1
        self._writer: pq.ParquetWriter | None = None
        self._bytes = 0.0

    def _roll(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._file += 1
        c, f = divmod(self._file, CHUNKS_SIZE)
        path = self.root / DATA_PATH.format(chunk_index=c, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        # Snappy, as lerobot writes; no dictionaries: floats and image bytes rarely repeat, and
        # trying costs a fifth of the write.
        self._writer = pq.ParquetWriter(
            path, self.schema, compression="snappy", use_dictionary=False
        )
        self._bytes = 0.0

    def add(self, table: pa.Table, lengths: list[int], meta: list[dict[str, Any]]) -> None:
        """Appends episodes: ``table`` holds their rows in order, ``lengths`` their frame
        counts, ``meta`` each one's ``meta/episodes`` entries (``tasks``, ``videos/...``)."""
        if sum(lengths) != table.num_rows or len(meta) != len(lengths):
            raise ValueError(f"{sum(lengths)} frames in lengths, {table.num_rows} rows")
        per_row = table.nbytes / max(table.num_rows, 1) / 2**20  # MB
        start = row = 0
        while start < len(lengths):
            full = self._bytes > 0 and self._bytes + lengths[start] * per_row > self.file_mb
            if self._writer is None or full:
                self._roll()
            # As many whole episodes as fit in the current file (at least one).
            stop, size = start, self._bytes
            while stop < len(lengths) and (
                stop == start or size + lengths[stop] * per_row <= self.file_mb
            ):
                size += lengths[stop] * per_row
                stop += 1
            n = int(sum(lengths[start:stop]))
            self._write(table.slice(row, n), lengths[start:stop], meta[start:stop])
            row, start, self._bytes = row + n, stop, size

    def _write(self, part: pa.Table, lengths: list[int], meta: list[dict[str, Any]]) -> None:
        first = len(self.episodes)
        ids = np.repeat(np.arange(first, first + len(lengths), dtype=np.int64), lengths)
        index = np.arange(self.frames, self.frames + part.num_rows, dtype=np.int64)
        part = part.append_column("episode_index", pa.array(ids)).append_column(
            "index", pa.array(index)
        )
        assert self._writer is not None  # _roll ran before the first write
        self._writer.write_table(part.select(self.schema.names).cast(self.schema))
        c, f = divmod(self._file, CHUNKS_SIZE)
        for n, m in zip(lengths, meta, strict=True):
            self.episodes.append(
                {
                    "episode_index": len(self.episodes),
                    "tasks": list(m["tasks"]),
                    "length": n,
                    "data/chunk_index": c,
                    "data/file_index": f,
                    "dataset_from_index": self.frames,
                    "dataset_to_index": self.frames + n,
                    **{k: v for k, v in m.items() if k != "tasks"},
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                }
            )
            self.frames += n

    def close(self, tasks: list[str], stats: dict[str, dict[str, Any]]) -> None:
        """Writes the meta files: ``tasks`` (task_index order) and lerobot's ``stats``."""
        if self._writer is not None:
            self._writer.close()
        meta = self.root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), self.root / EPISODES_PATH)
        _write_tasks(meta / "tasks.parquet", tasks)
        videos = any(f["dtype"] == "video" for f in self.features.values())
        info = {
            "codebase_version": "v3.0",
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.frames,
            "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": self.file_mb,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if videos else None,
            "features": self.features,
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        (meta / "stats.json").write_text(json.dumps(stats, indent=1))


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as lerobot writes it (pandas: the task text is the index)."""
    pandas = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    table = pa.table(
        {
            "task_index": pa.array(range(len(tasks)), pa.int64()),
            "__index_level_0__": pa.array(tasks, pa.large_string()),
        },
    ).replace_schema_metadata({b"pandas": json.dumps(pandas).encode()})
    pq.write_table(table, path)


def mix_columns(root: str | Path, columns: list[str]) -> pa.Table:
    """The given columns of every member of the mix at ``root``, members in order and each in
    ``index`` order, with a ``dataset_index`` column (the member's position) added."""
    from abot.data.lerobot_io import read_columns

    tables = []
    for d, entry in enumerate(read_mix(root)["datasets"]):
        t = read_columns(Path(root) / entry["path"], columns)
        tables.append(t.append_column("dataset_index", pa.array(np.full(len(t), d, np.int64))))
    return pa.concat_tables(tables, promote_options="permissive")
