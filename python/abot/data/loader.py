"""Chunked loading of UniACT datasets (and of raw LeRobot sources, for checking).

Every column is read once with pyarrow into memory; an item is then a few array gathers, and a
batch (:meth:`UniActDataset.get_batch`) is the same gathers vectorised. Images stay PNG bytes
until an item asks for them. :func:`make_loader` hands whole batches of indices to the workers
and sends numpy arrays back (pickled by value: ten times cheaper than torch's shared-memory
tensors for batches this small), turning them into tensors in the main process.

Items of :class:`UniActDataset` (batches add a leading B):

    observation.images.<cam>  (3, H, W) uint8, per camera of the dataset
    camera_mask               (C,) bool, which views are real (missing ones are black)
    instruction               str, the episode's task; subtask: str ("" where none)
    observation.state         (14,) float32, normalised
    action                    (H, 14) float32, normalised unified actions
    action_mask               (H, 14) bool: False for padded dims and steps past the end
    embodiment_id, dataset_id int64

Steps past an episode's end are zero-motion deltas with the gripper held at its last command.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, Sampler, SequentialSampler

from abot.data import convert as names
from abot.data.lerobot_io import decode_png, fixed_list, read_columns, read_info, read_tasks
from abot.data.stats import load_stats
from abot_core.codec import normalize

Mode = Literal["min_max", "quantile", "mean_std"]
Level = Literal["dataset", "embodiment", "overall"]

INSTRUCTION = "instruction"
SUBTASK = "subtask"
EMBODIMENT_ID = "embodiment_id"
DATASET_ID = "dataset_id"


def _episode_ends(episode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the global index of its episode's first frame and one past its last (frames
    sorted by index, episodes contiguous)."""
    n = len(episode)
    change = np.flatnonzero(np.diff(episode)) + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [n]])
    seg = np.repeat(np.arange(len(starts)), stops - starts)
    return starts[seg], stops[seg]


class _Images:
    """PNG bytes of one image column; decoded on request."""

    def __init__(self, column: pa.ChunkedArray) -> None:
        self.data = column.combine_chunks().field("bytes")

    def get(self, i: int) -> np.ndarray:
        return decode_png(self.data[i].as_py())

    def batch(self, idx: np.ndarray) -> np.ndarray:
        return np.stack([self.get(int(i)) for i in idx]).transpose(0, 3, 1, 2)  # (B, 3, H, W)


class UniActDataset(Dataset):
    """A UniACT dataset written by :func:`abot.data.convert.convert`, as chunked items.

    Args:
        root: the dataset folder.
        horizon: H, the number of future actions per item.
        mode: normalisation ("min_max" default, "quantile", "mean_std").
        level: which statistics normalise a frame: its dataset's (default), its embodiment's,
            or the overall ones.
        cameras: camera names to return (default all; ``()`` for numbers only).
        clip: clip quantile-normalised values to [-1, 1].
        native_state: also return each frame's source state vector as it was recorded
            (``observation.native_state``, zero-padded to the widest source, not normalised):
            the privileged state of simulated sources, e.g. MetaWorld's object poses.
    """

    def __init__(
        self,
        root: str | Path,
        horizon: int = 16,
        mode: Mode = "min_max",
        level: Level = "dataset",
        cameras: Sequence[str] | None = None,
        clip: bool = False,
        native_state: bool = False,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.root = Path(root)
        self.horizon = horizon
        info = read_info(self.root)
        meta_path = self.root / names.META_SOURCES
        if not meta_path.is_file():
            raise FileNotFoundError(f"{self.root}: no {names.META_SOURCES}; not a UniACT dataset")
        import json

        self.meta = json.loads(meta_path.read_text())
        all_cams = list(self.meta["cameras"])
        self.cameras = all_cams if cameras is None else list(cameras)
        unknown = set(self.cameras) - set(all_cams)
        if unknown:
            raise ValueError(f"cameras {sorted(unknown)} not in the dataset; it has {all_cams}")
        self.fps = float(info["fps"])
        img_cols = [names.IMAGE_PREFIX + c for c in self.cameras]
        if native_state and names.NATIVE_STATE not in info["features"]:
            raise ValueError(
                f"native_state: {self.root} has no {names.NATIVE_STATE} column (converted by an "
                "older abot); convert the sources again"
            )
        native_cols = [names.NATIVE_STATE] if native_state else []
        table = read_columns(
            self.root,
            [
                names.ACTION,
                names.STATE,
                names.ACTION_MASK,
                names.CAMERA_MASK,
                names.DATASET_INDEX,
                names.EMBODIMENT_INDEX,
                names.SUBTASK_INDEX,
                "episode_index",
                "task_index",
                *native_cols,
                *img_cols,
            ],
        )
        self.native = fixed_list(table, names.NATIVE_STATE, np.float32) if native_state else None
        if self.native is not None and not np.isfinite(self.native).all():
            row, dim = np.argwhere(~np.isfinite(self.native))[0]
            raise ValueError(
                f"native_state: frame {row}, dim {dim} of {names.NATIVE_STATE} is "
                f"{self.native[row, dim]}; the source state holds non-finite values (only the "
                "dims the spec maps are checked at conversion)"
            )
        action = fixed_list(table, names.ACTION)  # (N, 14)
        state = fixed_list(table, names.STATE)
        self.mask = fixed_list(table, names.ACTION_MASK, bool)
        self.camera_mask = fixed_list(table, names.CAMERA_MASK, bool)
        cam_pos = [all_cams.index(c) for c in self.cameras]
        self.camera_mask = self.camera_mask[:, cam_pos] if all_cams else self.camera_mask[:, :0]
        self.dataset = fixed_list(table, names.DATASET_INDEX, np.int64)[:, 0]
        self.embodiment = fixed_list(table, names.EMBODIMENT_INDEX, np.int64)[:, 0]
        self.subtask = fixed_list(table, names.SUBTASK_INDEX, np.int64)[:, 0]
        self.task = fixed_list(table, "task_index", np.int64)[:, 0]
        self.episode = fixed_list(table, "episode_index", np.int64)[:, 0]
        self.start, self.stop = _episode_ends(self.episode)
        self.tasks = read_tasks(self.root)
        self.subtasks = list(self.meta["subtasks"])
        self.images = {
            c: _Images(table[col]) for c, col in zip(self.cameras, img_cols, strict=True)
        }

        stats = load_stats(self.root)
        ds_names = [d["name"] for d in self.meta["datasets"]]
        embodiments = list(self.meta["embodiments"])
        # Held-gripper pad rows: zero motion, the gripper of the episode's last action.
        pad = np.zeros_like(action)
        last = self.stop - 1
        pad[:, 6], pad[:, 13] = action[last, 6], action[last, 13]
        self.action = np.zeros(action.shape, dtype=np.float32)
        self.state = np.zeros(state.shape, dtype=np.float32)
        self.pad = np.zeros(action.shape, dtype=np.float32)
        self.mode, self.level = mode, level
        self.groups: dict[int, dict[str, Any]] = {}  # dataset id -> the statistics it uses
        for d in np.unique(self.dataset):
            rows = self.dataset == d
            name = ds_names[int(d)]
            if level == "dataset":
                group = stats["datasets"][name]
            elif level == "embodiment":
                group = stats["embodiments"][embodiments[int(self.embodiment[rows][0])]]
            elif level == "overall":
                group = stats["overall"]
            else:
                raise ValueError(f"level must be dataset, embodiment or overall, got {level!r}")
            m = self.mask[rows][0]
            self.groups[int(d)] = group
            for src, dst in ((action, self.action), (pad, self.pad)):
                dst[rows] = normalize(src[rows], group["action"], mode=mode, mask=m, clip=clip)
            self.state[rows] = normalize(
                state[rows], group["observation.state"], mode=mode, mask=m, clip=clip
            )

    def __len__(self) -> int:
        return len(self.action)

    def unnormalize_actions(self, x: np.ndarray, dataset_ids: np.ndarray) -> np.ndarray:
        """Normalised unified chunks (B, H, 14) back to unified units (m, rad, gripper 0–1),
        each with its dataset's statistics; padded dims stay 0."""
        from abot_core.codec import unnormalize

        out = np.zeros(x.shape, dtype=np.float64)
        for d in np.unique(dataset_ids):
            rows = dataset_ids == d
            m = self.mask[self.dataset == d][0]
            out[rows] = unnormalize(
                np.asarray(x[rows], dtype=np.float64), self.groups[int(d)]["action"],
                mode=self.mode, mask=m,
            )  # fmt: skip
        return out

    def _chunks(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        steps, valid = _window(idx, self.horizon, self.stop)
        actions = np.where(valid[..., None], self.action[steps], self.pad[idx, None])
        mask = valid[..., None] & self.mask[idx, None]
        return actions, mask  # (B, H, 14), (B, H, 14)

    def get_batch(self, indices: Sequence[int]) -> dict[str, Any]:
        """The items at ``indices`` collated (leading dim B), as numpy arrays and lists."""
        idx = _check_indices(indices, len(self))
        actions, mask = self._chunks(idx)
        batch: dict[str, Any] = {
            names.STATE: self.state[idx],
            names.ACTION: actions,
            names.ACTION_MASK: mask,
            names.CAMERA_MASK: self.camera_mask[idx],
            EMBODIMENT_ID: self.embodiment[idx],
            DATASET_ID: self.dataset[idx],
            INSTRUCTION: [self.tasks[int(t)] for t in self.task[idx]],
            SUBTASK: [self.subtasks[int(s)] if s >= 0 else "" for s in self.subtask[idx]],
        }
        if self.native is not None:
            batch[names.NATIVE_STATE] = self.native[idx]
        for cam, images in self.images.items():
            batch[names.IMAGE_PREFIX + cam] = images.batch(idx)
        return batch

    def __getitem__(self, i: int) -> dict[str, Any]:
        return _item(self.get_batch([i]))

    @property
    def native_dim(self) -> int:
        """Width of ``observation.native_state`` (0 unless asked for)."""
        return 0 if self.native is None else self.native.shape[1]


def _window(idx: np.ndarray, horizon: int, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices (B, H) of each item's chunk, clamped to its episode's last frame, and
    which of them lie inside the episode."""
    steps = idx[:, None] + np.arange(horizon)
    valid = steps < stop[idx, None]
    return np.minimum(steps, stop[idx, None] - 1), valid


def _check_indices(indices: Sequence[int], n: int) -> np.ndarray:
    idx = np.asarray(indices, dtype=np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= n):
        bad = int(idx[(idx < 0) | (idx >= n)][0])
        raise IndexError(f"index {bad} out of range for {n} frames")
    return idx


def _to_torch(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}


def _item(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: v[0] for k, v in _to_torch(batch).items()}


class RawDataset(Dataset):
    """A LeRobot v3.0 root read with the same machinery but no conversion: native columns,
    chunks padded as lerobot pads them (the last valid frame repeated, ``<key>_is_pad``).

    Args:
        root: the dataset root.
        horizon: H future steps for each key of ``chunked``.
        chunked: keys loaded as (H, ...) chunks (default: ``action``).
        keys: other numeric keys loaded per frame (default: ``observation.state``).
        images: image keys (PNG in parquet) returned as (3, H, W) uint8.
    """

    def __init__(
        self,
        root: str | Path,
        horizon: int = 16,
        chunked: Sequence[str] = ("action",),
        keys: Sequence[str] = ("observation.state",),
        images: Sequence[str] = (),
    ) -> None:
        self.root = Path(root)
        self.horizon = horizon
        read_info(self.root)
        table = read_columns(self.root, [*chunked, *keys, *images, "episode_index"])
        self.chunked = {k: fixed_list(table, k, np.float32) for k in chunked}
        self.keys = {k: fixed_list(table, k, np.float32) for k in keys}
        self.images = {k: _Images(table[k]) for k in images}
        episode = fixed_list(table, "episode_index", np.int64)[:, 0]
        self.start, self.stop = _episode_ends(episode)

    def __len__(self) -> int:
        return len(self.start)

    def get_batch(self, indices: Sequence[int]) -> dict[str, np.ndarray]:
        """The items at ``indices`` collated (leading dim B), as numpy arrays."""
        idx = _check_indices(indices, len(self))
        steps, valid = _window(idx, self.horizon, self.stop)
        pad = ~valid
        out = {k: v[idx] for k, v in self.keys.items()}
        for k, v in self.chunked.items():
            out[k] = v[steps]
            out[f"{k}_is_pad"] = pad
        for k, images in self.images.items():
            out[k] = images.batch(idx)
        return out

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return _item(self.get_batch([i]))


class _Batches(Dataset):
    """Index = a list of frame indices; item = that batch (numpy), for the workers."""

    def __init__(self, dataset: UniActDataset | RawDataset) -> None:
        self.dataset = dataset

    def __getitem__(self, indices: list[int]) -> dict[str, Any]:
        return self.dataset.get_batch(indices)


def _keep(batch: Any) -> Any:
    return batch


class Loader:
    """Batches of a dataset as tensors, drawn by a sampler, optionally from worker processes.

    Build it with :func:`make_loader`. The sampler runs in this process, so ``set_epoch`` on it
    takes effect at the next ``iter`` even with persistent workers. With workers, each worker
    task is ``group`` consecutive batches, split again here: torch's per-message cost (about
    0.4 ms here) is paid once per group.
    """

    def __init__(
        self,
        dataset: UniActDataset | RawDataset,
        batch_size: int,
        sampler: Sampler[int],
        num_workers: int,
        persistent_workers: bool,
        drop_last: bool,
        group: int = 8,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.sampler, self.batch_size, self.drop_last = sampler, batch_size, drop_last
        self._base = self._consumed = 0
        self.group = group if num_workers > 0 else 1
        self._loader = DataLoader(
            _Batches(dataset),
            batch_size=None,
            sampler=BatchSampler(sampler, batch_size * self.group, False),
            num_workers=num_workers,
            persistent_workers=persistent_workers and num_workers > 0,
            collate_fn=_keep,
        )

    def __iter__(self) -> Iterator[dict[str, Any]]:
        b = self.batch_size
        self._base, self._consumed = int(getattr(self.sampler, "_start", 0)), 0
        for big in self._loader:
            n = len(big[names.ACTION])
            for i in range(0, n, b):
                if self.drop_last and i + b > n:
                    return
                batch = {k: v[i : i + b] for k, v in big.items()}
                self._consumed += len(batch[names.ACTION])
                yield _to_torch(batch)

    def state_dict(self) -> dict[str, int]:
        """The sampler's state at what this loader has handed out (workers and prefetching
        draw ahead of it); restore with ``sampler.load_state_dict``."""
        state = dict(self.sampler.state_dict())  # type: ignore[attr-defined]
        state["position"] = self._base + self._consumed
        return state

    def __len__(self) -> int:
        n = len(self.sampler)  # type: ignore[arg-type]
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)


def make_loader(
    dataset: UniActDataset | RawDataset,
    batch_size: int = 32,
    sampler: Sampler[int] | None = None,
    num_workers: int = 0,
    persistent_workers: bool = False,
    drop_last: bool = False,
) -> Loader:
    """Batches of ``dataset`` (tensors), each gathered in one vectorised call.

    ``sampler`` decides which frames are drawn (see :mod:`abot.data.sampling`; default: each
    frame once, in order). Forked workers are safe: abot_core switches its thread pool off in
    them.
    """
    return Loader(
        dataset,
        batch_size,
        sampler if sampler is not None else SequentialSampler(range(len(dataset))),
        num_workers,
        persistent_workers,
        drop_last,
    )
