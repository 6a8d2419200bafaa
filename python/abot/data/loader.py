"""Chunked loading of UniACT mixes (and of raw LeRobot sources, for checking).

Every numeric column of every member is read once with pyarrow into memory; an item is then a
few array gathers, and a batch (:meth:`UniActDataset.get_batch`) is the same gathers
vectorised. Images stay encoded until a batch asks for them: PNG bytes are decoded, video
frames decoded from the members' mp4 files with decoders kept open per process, a batch's
frames grouped by file and taken in time order (:class:`abot.data.video.VideoFrames`), then
resized to ``image_size``. :func:`make_loader` hands whole batches of indices to the workers,
so all of that happens there, and sends numpy arrays back (pickled by value: ten times cheaper
than torch's shared-memory tensors for batches this small), turning them into tensors in the
main process.

Items of :class:`UniActDataset` (batches add a leading B):

    observation.images.<cam>  (3, S, S) uint8, per camera of the mix (black where a dataset
                              lacks the camera)
    camera_mask               (C,) bool, which views are real
    instruction               str, the episode's task; subtask: str ("" where none)
    observation.state         (14,) float32, normalised
    action                    (H, 14) float32, normalised unified actions
    action_mask               (H, 14) bool: False for padded dims and steps past the end
    embodiment_id, dataset_id int64

Steps past an episode's end are zero-motion deltas with the gripper held at its last command.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, Sampler, SequentialSampler

from abot import keys
from abot.data import uniact as names
from abot.data.images import resize
from abot.data.lerobot_io import (
    decode_png,
    fixed_list,
    read_columns,
    read_episodes,
    read_info,
    read_tasks,
)
from abot.data.stats import load_stats
from abot.data.video import VideoFrames
from abot_core.codec import GRIPPER_DIMS, normalize

Mode = Literal["min_max", "quantile", "mean_std"]
Level = Literal["dataset", "embodiment", "overall"]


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

    def frames(self, idx: np.ndarray) -> list[np.ndarray]:
        return [self.get(int(i)) for i in idx]

    def batch(self, idx: np.ndarray) -> np.ndarray:
        return np.stack(self.frames(idx)).transpose(0, 3, 1, 2)  # (B, 3, H, W)


class _Video:
    """One video camera of one member: each frame's file and time in it."""

    def __init__(
        self,
        key: str,
        episodes: Any,
        episode: np.ndarray,
        timestamp: np.ndarray,
        decoder: VideoFrames,
    ) -> None:
        files = episodes.video_file[key]  # per member episode
        self.paths = sorted(set(files))
        ids = {f: i for i, f in enumerate(self.paths)}
        self.file = np.array([ids[f] for f in files], dtype=np.int64)[episode]  # (N,)
        self.time = episodes.video_span[key][episode, 0] + timestamp  # (N,) seconds in its file
        self.decoder = decoder

    def frames(self, idx: np.ndarray) -> list[np.ndarray]:
        out: list[np.ndarray] = [np.empty(0)] * len(idx)
        files = self.file[idx]
        for f in np.unique(files):
            at = np.flatnonzero(files == f)
            for i, img in zip(
                at, self.decoder.frames(self.paths[f], self.time[idx[at]]), strict=True
            ):
                out[i] = img
        return out


class _Camera:
    """One UniACT camera across the mix: per dataset its frames (or None: the dataset lacks
    it), served at ``size`` x ``size`` (None: as stored, which must then agree)."""

    def __init__(
        self, sources: list[Any], shapes: list[tuple[int, int] | None], size: int | None
    ) -> None:
        self.sources, self.size = sources, size
        known = {s for s in shapes if s is not None}
        self.shape = (size, size) if size else (known.pop() if known else (0, 0))

    def batch(self, dataset: np.ndarray, local: np.ndarray) -> np.ndarray:
        h, w = self.shape
        out = np.zeros((len(local), h, w, 3), dtype=np.uint8)
        for d in np.unique(dataset):
            source = self.sources[int(d)]
            if source is None:
                continue
            at = np.flatnonzero(dataset == d)
            frames = np.stack(source.frames(local[at]))
            out[at] = resize(frames, self.size) if self.size else frames
        return out.transpose(0, 3, 1, 2)  # (B, 3, H, W)


class UniActDataset(Dataset):
    """A UniACT mix written by :func:`abot.data.convert.convert`, as chunked items.

    Args:
        root: the mix's folder.
        horizon: H, the number of future actions per item.
        mode: normalisation ("min_max" default, "quantile", "mean_std").
        level: which statistics normalise a frame: its dataset's (default), its embodiment's,
            or the overall ones.
        cameras: camera names to return (default all of the mix's; ``()`` for numbers only).
        clip: clip quantile-normalised values to [-1, 1].
        native_state: also return each frame's source state vector as it was recorded
            (``observation.native_state``, zero-padded to the widest source, not normalised):
            the privileged state of simulated sources, e.g. MetaWorld's object poses.
        image_size: serve every camera resized to this square size (default: as stored, which
            needs every dataset's frames of a camera to have one shape).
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
        image_size: int | None = None,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if image_size is not None and image_size < 1:
            raise ValueError(f"image_size must be >= 1, got {image_size}")
        if mode not in ("min_max", "quantile", "mean_std"):
            raise ValueError(f"mode must be min_max, quantile or mean_std, got {mode!r}")
        if level not in ("dataset", "embodiment", "overall"):
            raise ValueError(f"level must be dataset, embodiment or overall, got {level!r}")
        self.root = Path(root)
        self.horizon = horizon
        self.meta = names.read_mix(self.root)
        all_cams = list(self.meta["cameras"])
        self.cameras = all_cams if cameras is None else list(cameras)
        unknown = set(self.cameras) - set(all_cams)
        if unknown:
            raise ValueError(f"cameras {sorted(unknown)} not in the dataset; it has {all_cams}")
        entries = self.meta["datasets"]
        embodiments = list(self.meta["embodiments"])
        # A decoder per camera, so that the cameras of a batch can decode on threads of their
        # own (see camera_threads).
        self.decoders = {c: VideoFrames(max_open=32, backend="auto") for c in self.cameras}
        self.camera_threads = 1
        self._pool: tuple[int, ThreadPoolExecutor] | None = None
        parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("action", "state", "mask", "subtask", "task", "episode", "native")
        }
        self.tasks: dict[int, str] = {}
        per_camera: dict[str, list[Any]] = {c: [] for c in self.cameras}
        shapes: dict[str, list[tuple[int, int] | None]] = {c: [] for c in self.cameras}
        sizes = []
        episodes = 0
        for entry in entries:
            member = self.root / entry["path"]
            info = read_info(member)
            local = {name: key for key, name in entry["cameras"].items()}
            png = [
                c
                for c in self.cameras
                if c in local and info["features"][keys.IMAGE_PREFIX + c]["dtype"] == "image"
            ]
            table = read_columns(
                member,
                [
                    keys.ACTION,
                    keys.STATE,
                    keys.ACTION_MASK,
                    keys.SUBTASK_INDEX,
                    "episode_index",
                    "task_index",
                    "timestamp",
                    *([keys.NATIVE_STATE] if native_state else []),
                    *(keys.IMAGE_PREFIX + c for c in png),
                ],
            )
            episode = fixed_list(table, "episode_index", np.int64)[:, 0]
            tasks = read_tasks(member)
            offset = len(self.tasks)
            self.tasks.update({offset + i: t for i, t in tasks.items()})
            parts["action"].append(fixed_list(table, keys.ACTION))
            parts["state"].append(fixed_list(table, keys.STATE))
            parts["mask"].append(fixed_list(table, keys.ACTION_MASK, bool))
            parts["subtask"].append(fixed_list(table, keys.SUBTASK_INDEX, np.int64)[:, 0])
            parts["task"].append(fixed_list(table, "task_index", np.int64)[:, 0] + offset)
            parts["episode"].append(episode + episodes)
            if native_state:
                parts["native"].append(fixed_list(table, keys.NATIVE_STATE, np.float32))
            episodes += int(episode.max()) + 1 if len(episode) else 0
            sizes.append((len(episode), embodiments.index(entry["embodiment"])))
            videos = None
            for c in self.cameras:
                feat = info["features"].get(keys.IMAGE_PREFIX + c)
                if c not in local or feat is None:
                    per_camera[c].append(None)
                    shapes[c].append(None)
                    continue
                shapes[c].append(tuple(feat["shape"][:2]))
                if feat["dtype"] == "image":
                    per_camera[c].append(_Images(table[keys.IMAGE_PREFIX + c]))
                else:
                    videos = videos or read_episodes(member, info)
                    stamps = fixed_list(table, "timestamp")[:, 0]
                    per_camera[c].append(
                        _Video(keys.IMAGE_PREFIX + c, videos, episode, stamps, self.decoders[c])
                    )
        for c in self.cameras:
            known = {s for s in shapes[c] if s is not None}
            if image_size is None and len(known) > 1:
                raise ValueError(
                    f"camera {c!r} is stored at different sizes across the mix's datasets "
                    f"({sorted(known)}); give image_size to serve them at one size"
                )
        self.image_size = image_size
        self.images = {c: _Camera(per_camera[c], shapes[c], image_size) for c in self.cameras}
        action = np.concatenate(parts["action"])
        state = np.concatenate(parts["state"])
        self.mask = np.concatenate(parts["mask"])
        self.subtask = np.concatenate(parts["subtask"])
        self.task = np.concatenate(parts["task"])
        self.episode = np.concatenate(parts["episode"])
        self.dataset = np.repeat(np.arange(len(sizes)), [n for n, _ in sizes])
        self.embodiment = np.repeat([e for _, e in sizes], [n for n, _ in sizes]).astype(np.int64)
        self.local = np.concatenate([np.arange(n) for n, _ in sizes]).astype(np.int64)
        present = np.array(
            [[per_camera[c][d] is not None for c in self.cameras] for d in range(len(sizes))],
            dtype=bool,
        ).reshape(len(sizes), -1)
        self.camera_mask = present[self.dataset]
        self.native: np.ndarray | None = None
        if native_state:
            width = max(x.shape[1] for x in parts["native"])
            self.native = np.zeros((len(self.episode), width), dtype=np.float32)
            row = 0
            for x in parts["native"]:
                self.native[row : row + len(x), : x.shape[1]] = x
                row += len(x)
            if not np.isfinite(self.native).all():
                r, dim = np.argwhere(~np.isfinite(self.native))[0]
                raise ValueError(
                    f"native_state: frame {r}, dim {dim} of {keys.NATIVE_STATE} is "
                    f"{self.native[r, dim]}; the source state holds non-finite values (only "
                    "the dims the spec maps are checked at conversion)"
                )
        self.start, self.stop = _episode_ends(self.episode)
        self.subtasks = list(self.meta["subtasks"])

        stats = load_stats(self.root)
        # Held-gripper pad rows: zero motion, the gripper of the episode's last action.
        pad = np.zeros_like(action)
        last = self.stop - 1
        grip = np.array(GRIPPER_DIMS)
        pad[:, grip] = action[np.ix_(last, grip)]
        self.action = np.zeros(action.shape, dtype=np.float32)
        self.state = np.zeros(state.shape, dtype=np.float32)
        self.pad = np.zeros(action.shape, dtype=np.float32)
        self.mode, self.level = mode, level
        self.groups: dict[int, dict[str, Any]] = {}  # dataset id -> the statistics it uses
        for d, entry in enumerate(entries):
            rows = self.dataset == d
            if level == "dataset":
                group = stats["datasets"][entry["name"]]
            elif level == "embodiment":
                group = stats["embodiments"][entry["embodiment"]]
            else:
                group = stats["overall"]
            m = self.mask[rows][0]
            self.groups[d] = group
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
                np.asarray(x[rows], dtype=np.float64),
                self.groups[int(d)]["action"],
                mode=self.mode,
                mask=m,
            )
        return out

    def _chunks(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        steps, valid = _window(idx, self.horizon, self.stop)
        actions = np.where(valid[..., None], self.action[steps], self.pad[idx, None])
        mask = valid[..., None] & self.mask[idx, None]
        return actions, mask  # (B, H, 14), (B, H, 14)

    def get_batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, Any]:
        """The items at ``indices`` collated (leading dim B), as numpy arrays and lists."""
        idx = _check_indices(indices, len(self))
        actions, mask = self._chunks(idx)
        batch: dict[str, Any] = {
            keys.STATE: self.state[idx],
            keys.ACTION: actions,
            keys.ACTION_MASK: mask,
            keys.CAMERA_MASK: self.camera_mask[idx],
            keys.EMBODIMENT_ID: self.embodiment[idx],
            keys.DATASET_ID: self.dataset[idx],
            keys.INSTRUCTION: [self.tasks[int(t)] for t in self.task[idx]],
            keys.SUBTASK: [self.subtasks[int(s)] if s >= 0 else "" for s in self.subtask[idx]],
        }
        if self.native is not None:
            batch[keys.NATIVE_STATE] = self.native[idx]
        d, local = self.dataset[idx], self.local[idx]
        if self.camera_threads > 1 and len(self.images) > 1:
            # Decoding and resizing let go of the GIL: the cameras run side by side.
            pool = self._camera_pool()
            done = {c: pool.submit(im.batch, d, local) for c, im in self.images.items()}
            for cam, future in done.items():
                batch[keys.IMAGE_PREFIX + cam] = future.result()
        else:
            for cam, images in self.images.items():
                batch[keys.IMAGE_PREFIX + cam] = images.batch(d, local)
        return batch

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_pool": None}  # a worker starts its own threads

    def _camera_pool(self) -> ThreadPoolExecutor:
        if self._pool is None or self._pool[0] != os.getpid():  # threads do not survive a fork
            self._pool = (os.getpid(), ThreadPoolExecutor(self.camera_threads))
        return self._pool[1]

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


def _check_indices(indices: Sequence[int] | np.ndarray, n: int) -> np.ndarray:
    idx = np.asarray(indices, dtype=np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= n):
        bad = int(idx[(idx < 0) | (idx >= n)][0])
        raise IndexError(f"index {bad} out of range for {n} frames")
    return idx


def to_torch(batch: dict[str, Any]) -> dict[str, Any]:
    """A batch's numpy arrays as tensors (sharing their memory); other values as they are."""
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}


def _item(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: v[0] for k, v in to_torch(batch).items()}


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

    def get_batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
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
    """Index = a list of frame indices; item = that batch (numpy), for the workers; with a
    ``transform``, the list of its ``batch_size`` batches, each as tensors and transformed."""

    def __init__(
        self,
        dataset: UniActDataset | RawDataset,
        batch_size: int,
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None,
    ) -> None:
        self.dataset, self.batch_size, self.transform = dataset, batch_size, transform

    def __getitem__(self, indices: list[int]) -> Any:
        big = self.dataset.get_batch(indices)
        if self.transform is None:
            return big
        b = self.batch_size
        return [
            self.transform(to_torch({k: v[i : i + b] for k, v in big.items()}))
            for i in range(0, len(indices), b)
        ]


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
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.sampler, self.batch_size, self.drop_last = sampler, batch_size, drop_last
        self._base = self._consumed = 0
        self.group = group if num_workers > 0 else 1
        self._loader = DataLoader(
            _Batches(dataset, batch_size, transform),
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
            if isinstance(big, list):  # split and transformed in the worker
                parts = big
            else:
                n = len(big[keys.ACTION])
                parts = [
                    to_torch({k: v[i : i + b] for k, v in big.items()}) for i in range(0, n, b)
                ]
            for batch in parts:
                if self.drop_last and len(batch[keys.ACTION]) < b:
                    return
                self._consumed += len(batch[keys.ACTION])
                yield batch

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
    transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> Loader:
    """Batches of ``dataset`` (tensors), each gathered in one vectorised call; ``transform``
    (picklable) runs on each batch in the workers, e.g. a VLM's processor.

    ``sampler`` decides which frames are drawn (see :mod:`abot.data.sampling`; default: each
    frame once, in order). Forked workers are safe: abot_core switches its thread pool off in
    them. Without workers, a :class:`UniActDataset`'s cameras decode on a thread each (up to
    the CPU count); with workers, each worker decodes on one.
    """
    if isinstance(dataset, UniActDataset):
        cams = len(dataset.images)
        dataset.camera_threads = min(cams, os.cpu_count() or 1) if num_workers == 0 else 1
    return Loader(
        dataset,
        batch_size,
        sampler if sampler is not None else SequentialSampler(range(len(dataset))),
        num_workers,
        persistent_workers,
        drop_last,
        transform=transform,
    )
