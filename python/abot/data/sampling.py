"""Which frames training draws: trajectory-, task- and embodiment-uniform sampling and the
ABot-M0 report's multi-level stratified sampler, plus the diagnostics of its § on sampling.

Every strategy is a probability per frame; a :class:`FrameSampler` draws from it with
replacement, deterministically per (seed, epoch), and splits one global stream between DDP
ranks (rank r takes draws r, r + W, r + 2W, ...), so ranks never share a draw position.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch.utils.data import Sampler

from abot.policy.config import INNER
from abot_core.codec import ARM_DIM, LEFT


@dataclass(frozen=True)
class FrameIndex:
    """What the samplers need to know about each frame (all arrays (N,))."""

    episode: np.ndarray  # global episode id
    dataset: np.ndarray
    embodiment: np.ndarray
    task: np.ndarray
    single_arm: np.ndarray  # bool: the left half of the unified action is empty
    dataset_names: tuple[str, ...] = ()

    @staticmethod
    def from_dataset(ds: Any) -> FrameIndex:
        """From a :class:`abot.data.loader.UniActDataset`."""
        return FrameIndex(
            episode=ds.episode,
            dataset=ds.dataset,
            embodiment=ds.embodiment,
            task=ds.task,
            single_arm=~ds.mask[:, LEFT : LEFT + ARM_DIM].any(axis=1),
            dataset_names=tuple(d["name"] for d in ds.meta["datasets"]),
        )

    def restrict(self, episodes: np.ndarray) -> np.ndarray:
        """Boolean (N,) of the frames belonging to ``episodes``."""
        return np.isin(self.episode, episodes)


def _uniform_over(groups: np.ndarray, episode: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Frame probabilities for: a group uniformly, then one of its episodes uniformly, then a
    frame of that episode uniformly (only frames in ``keep``)."""
    p = np.zeros(len(episode))
    if not keep.any():
        return p
    ep = episode[keep]
    _, ep_inv, ep_len = np.unique(ep, return_inverse=True, return_counts=True)
    # Each episode's group is its first kept frame's group (an episode's task is constant).
    first = np.unique(ep_inv, return_index=True)[1]
    ep_group = groups[keep][first]
    g_vals, g_inv, g_eps = np.unique(ep_group, return_inverse=True, return_counts=True)
    per_episode = 1.0 / (len(g_vals) * g_eps[g_inv])  # (E,)
    p[keep] = per_episode[ep_inv] / ep_len[ep_inv]
    return p


def frame_probabilities(
    index: FrameIndex,
    strategy: str,
    *,
    keep: np.ndarray | None = None,
    inner: str = "task",
    dataset_weights: Mapping[str, float] | None = None,
    single_arm_share: float | None = 0.5,
) -> np.ndarray:
    """Probability (N,) of drawing each frame.

    Args:
        index: the frames.
        strategy: "frame" (uniform over frames), "trajectory", "task", "embodiment" (uniform
            over those, then trajectory, then frame), or "multilevel": the report's stratified
            sampler — a fixed share for single-arm data, then dataset weights within each arm
            group, then ``inner`` ("task", "embodiment" or "trajectory") within each dataset.
        keep: frames that may be drawn (e.g. the training episodes); default all.
        inner: the level below the datasets for "multilevel".
        dataset_weights: relative weight per dataset name for "multilevel" (default equal);
            datasets left out weigh 0.
        single_arm_share: share of single-arm frames for "multilevel" (default 0.5); None keeps
            the arm groups at their dataset weights. An empty group gives its share away.
    """
    n = len(index.episode)
    keep = np.ones(n, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    if strategy == "frame":
        p = keep / max(keep.sum(), 1)
    elif strategy == "trajectory":
        p = _uniform_over(np.zeros(n, dtype=np.int64), index.episode, keep)
    elif strategy == "task":
        p = _uniform_over(index.task, index.episode, keep)
    elif strategy == "embodiment":
        p = _uniform_over(index.embodiment, index.episode, keep)
    elif strategy == "multilevel":
        p = _multilevel(index, keep, inner, dataset_weights, single_arm_share)
    else:
        raise ValueError(
            f"strategy must be frame, trajectory, task, embodiment or multilevel, got {strategy!r}"
        )
    total = p.sum()
    if total <= 0:
        raise ValueError("no frame can be drawn: every frame is excluded or weighs 0")
    return p / total


def _multilevel(
    index: FrameIndex,
    keep: np.ndarray,
    inner: str,
    weights: Mapping[str, float] | None,
    single_share: float | None,
) -> np.ndarray:
    if inner not in INNER:
        raise ValueError(f"inner must be one of {INNER}, got {inner!r}")
    names = index.dataset_names or tuple(str(d) for d in np.unique(index.dataset))
    weights = dict(weights) if weights is not None else dict.fromkeys(names, 1.0)
    unknown = set(weights) - set(names)
    if unknown:
        raise ValueError(f"dataset_weights names {sorted(unknown)} not in the mix {list(names)}")
    bad = {k: w for k, w in weights.items() if not (np.isfinite(w) and w >= 0)}
    if bad:
        raise ValueError(f"dataset_weights must be finite and >= 0, got {bad}")
    if single_share is not None and not 0.0 <= single_share <= 1.0:
        raise ValueError(f"single_arm_share must be in [0, 1], got {single_share}")
    groups = {
        "trajectory": np.zeros(len(keep), dtype=np.int64),
        "task": index.task,
        "embodiment": index.embodiment,
    }[inner]
    p = np.zeros(len(keep))
    arm_mass = {}
    for single in (True, False):
        part = np.zeros(len(keep))
        for d, name in enumerate(names):
            sel = keep & (index.dataset == d) & (index.single_arm == single)
            w = weights.get(name, 0.0)
            if w > 0 and sel.any():
                part += w * _uniform_over(groups, index.episode, sel)
        arm_mass[single] = part
    if single_share is None:
        return arm_mass[True] + arm_mass[False]
    shares = {True: single_share, False: 1.0 - single_share}
    live = [s for s in (True, False) if arm_mass[s].sum() > 0]
    for s in live:
        share = shares[s] if len(live) == 2 else 1.0
        p += share * arm_mass[s] / arm_mass[s].sum()
    return p


class FrameSampler(Sampler[int]):
    """Draws frame indices with replacement from per-frame probabilities.

    Deterministic per (seed, epoch); call :meth:`set_epoch` each epoch. With ``world_size`` >
    1 each rank yields its own positions of one global stream. :meth:`state_dict` /
    :meth:`load_state_dict` resume the same stream mid-epoch.

    Args:
        probabilities: (N,) frame probabilities (e.g. from :func:`frame_probabilities`).
        num_samples: draws per rank and epoch (default N // world_size).
        seed: base seed.
        rank, world_size: this process's DDP rank and the number of ranks.
    """

    def __init__(
        self,
        probabilities: np.ndarray,
        num_samples: int | None = None,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        p = np.asarray(probabilities, dtype=np.float64)
        if p.ndim != 1 or len(p) == 0:
            raise ValueError(f"probabilities must be a non-empty 1-D array, got shape {p.shape}")
        bad = np.flatnonzero(~np.isfinite(p) | (p < 0))
        if len(bad):
            raise ValueError(f"probabilities[{bad[0]}] = {p[bad[0]]}: expected finite and >= 0")
        if p.sum() <= 0:
            raise ValueError("probabilities are all 0: no frame can be drawn")
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(
                f"need 0 <= rank < world_size, got rank {rank}, world_size {world_size}"
            )
        self.p = p / p.sum()
        self.cdf = np.cumsum(self.p)
        self.num_samples = num_samples if num_samples is not None else max(1, len(p) // world_size)
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.epoch = 0
        self._start = 0

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch's stream, from its start when the epoch changes (the same epoch
        keeps a position restored by :meth:`load_state_dict`)."""
        if epoch != self.epoch:
            self.epoch, self._start = epoch, 0

    def draws(self, epoch: int) -> np.ndarray:
        """This rank's indices for ``epoch`` (num_samples,)."""
        rng = np.random.default_rng([self.seed, epoch])
        u = rng.random(self.num_samples * self.world_size)[self.rank :: self.world_size]
        return np.minimum(
            np.searchsorted(self.cdf, u * self.cdf[-1], side="right"), len(self.p) - 1
        )

    def __iter__(self) -> Iterator[int]:
        draws = self.draws(self.epoch)
        for i in range(self._start, len(draws)):
            self._start = i + 1
            yield int(draws[i])
        self._start = 0

    def __len__(self) -> int:
        return self.num_samples

    def state_dict(self) -> dict[str, int]:
        """Epoch and position within it (draws handed out; with a prefetching loader use
        :meth:`abot.data.loader.Loader.state_dict`, which counts what was consumed)."""
        return {"seed": self.seed, "epoch": self.epoch, "position": self._start}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Continues the stream where :meth:`state_dict` was taken."""
        self.seed, self.epoch, self._start = (
            int(state["seed"]),
            int(state["epoch"]),
            int(state["position"]),
        )


# --- diagnostics ------------------------------------------------------------------------------


def group_shares(p: np.ndarray, groups: np.ndarray) -> dict[int, float]:
    """Probability mass per group value."""
    vals, inv = np.unique(groups, return_inverse=True)
    return dict(zip(vals.tolist(), np.bincount(inv, weights=p).tolist(), strict=True))


def gini(shares: np.ndarray) -> float:
    """Gini coefficient of a probability vector (0 = equal, → 1 = concentrated)."""
    x = np.sort(np.asarray(shares, dtype=np.float64))
    n = len(x)
    if n == 0 or x.sum() == 0:
        return 0.0
    cum = np.cumsum(x) / x.sum()
    return float(1 - 2 * np.sum(cum - x / x.sum() / 2) / n)


def lorenz(shares: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lorenz curve (population share, probability share), both starting at 0."""
    x = np.sort(np.asarray(shares, dtype=np.float64))
    return np.linspace(0, 1, len(x) + 1), np.concatenate([[0], np.cumsum(x) / x.sum()])


def coverage(shares: np.ndarray, budgets: np.ndarray) -> np.ndarray:
    """Coverage@T: expected number of distinct skills drawn in T draws, for each T."""
    s = np.asarray(shares, dtype=np.float64)[None, :]
    t = np.asarray(budgets, dtype=np.float64)[:, None]
    return np.sum(1 - np.exp(t * np.log1p(-np.minimum(s, 1 - 1e-16))), axis=1)
