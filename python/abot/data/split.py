"""Validation episodes chosen per dataset, after the ABot-M0 report's rules: N random
trajectories, k per task, or k per embodiment — reproducible per seed and disjoint from the
training episodes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from abot.data.sampling import FrameIndex

KINDS = ("random", "per_task", "per_embodiment")


@dataclass(frozen=True)
class SplitRule:
    """``random``: n episodes of the dataset; ``per_task`` / ``per_embodiment``: n episodes of
    each task / embodiment. A group never gives up its last episode, so every dataset, task and
    embodiment that has two or more episodes keeps at least one for training."""

    kind: str = "random"
    n: int = 1

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"SplitRule.kind must be one of {KINDS}, got {self.kind!r}")
        if self.n < 0:
            raise ValueError(f"SplitRule.n must be >= 0, got {self.n}")


def _pick(rng: np.random.Generator, episodes: np.ndarray, n: int) -> np.ndarray:
    take = min(n, len(episodes) - 1)
    return rng.choice(episodes, size=take, replace=False) if take > 0 else episodes[:0]


def validation_episodes(
    index: FrameIndex, rules: Mapping[str, SplitRule] | None = None, seed: int = 0
) -> np.ndarray:
    """Sorted global episode ids held out for validation.

    Args:
        index: the frames of the mix.
        rules: per dataset name; datasets not named get ``SplitRule("random", 1)``.
        seed: the same seed gives the same episodes.
    """
    rules = dict(rules or {})
    names = index.dataset_names or tuple(str(d) for d in np.unique(index.dataset))
    unknown = set(rules) - set(names)
    if unknown:
        raise ValueError(
            f"split rules name datasets {sorted(unknown)} not in the mix {list(names)}"
        )
    out = []
    for d, name in enumerate(names):
        rule = rules.get(name, SplitRule())
        sel = index.dataset == d
        eps, first = np.unique(index.episode[sel], return_index=True)
        rng = np.random.default_rng([seed, d])
        if rule.kind == "random":
            out.append(_pick(rng, eps, rule.n))
            continue
        key = (index.task if rule.kind == "per_task" else index.embodiment)[sel][first]
        for g in np.unique(key):
            out.append(_pick(rng, eps[key == g], rule.n))
    return np.sort(np.concatenate(out)) if out else np.zeros(0, dtype=np.int64)
