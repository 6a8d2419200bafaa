"""Pooled normalisation statistics of a UniACT dataset: per dataset (one embodiment each), per
embodiment and overall, for the unified actions and states, masked dims left out.

Stored as ``meta/abot_stats.json``::

    {"quantiles": [...],
     "datasets":    {name: {"embodiment": e, "action": {...}, "observation.state": {...}}},
     "embodiments": {e: {"action": {...}, "observation.state": {...}}},
     "overall":     {"action": {...}, "observation.state": {...}}}

each ``{...}`` in lerobot's stats.json keys (mean, std, min, max, count, q01 ... q99). The
sketches that keep later merges exact — the datasets'; the embodiments' and the overall ones
are merges of them — go to ``meta/abot_sketches/<dataset>.<key>.json`` (``NormStats.load``
reads one back, mergeable): up to megabytes each, which the loader never needs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from abot.keys import ACTION, STATE
from abot_core.codec import UNIFIED_DIM, NormStats

KEYS = (ACTION, STATE)
SKETCHES = "abot_sketches"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


class GroupStats:
    """Accumulates statistics per dataset; embodiments and the overall figures are merges."""

    def __init__(self, quantiles: tuple[float, ...] = QUANTILES) -> None:
        self.quantiles = quantiles
        self.datasets: dict[str, dict[str, Any]] = {}

    def add(
        self, dataset: str, embodiment: str, action: np.ndarray, state: np.ndarray, mask: np.ndarray
    ) -> None:
        """Adds one episode: unified actions and states (T, 14) and the action mask (14,)."""
        entry = self.datasets.setdefault(
            dataset,
            {"embodiment": embodiment, **{k: NormStats(UNIFIED_DIM, self.quantiles) for k in KEYS}},
        )
        entry[ACTION].update(action, mask=mask)
        entry[STATE].update(state, mask=mask)

    def merged(self) -> tuple[dict[str, dict[str, NormStats]], dict[str, NormStats]]:
        """Per embodiment and overall statistics."""
        emb: dict[str, dict[str, NormStats]] = {}
        overall: dict[str, NormStats] = {}
        for entry in self.datasets.values():
            e = emb.setdefault(entry["embodiment"], {})
            for k in KEYS:
                e[k] = e[k].merge(entry[k]) if k in e else entry[k]
                overall[k] = overall[k].merge(entry[k]) if k in overall else entry[k]
        return emb, overall

    def to_dict(self) -> dict[str, Any]:
        """The JSON layout of the module docstring."""
        emb, overall = self.merged()

        def pack(d: dict[str, NormStats]) -> dict[str, Any]:
            return {k: d[k].to_dict() for k in KEYS}

        return {
            "quantiles": list(self.quantiles),
            "datasets": {
                n: {"embodiment": e["embodiment"], **pack(e)} for n, e in self.datasets.items()
            },
            "embodiments": {n: pack(e) for n, e in emb.items()},
            "overall": pack(overall),
        }

    def save(self, path: Path) -> None:
        """Writes :meth:`to_dict` as JSON to ``path``, and the datasets' sketches next to it
        (``abot_sketches/<dataset>.<key>.json``)."""
        path.write_text(json.dumps(self.to_dict(), indent=1))
        sketches = path.parent / SKETCHES
        sketches.mkdir(exist_ok=True)
        for name, entry in self.datasets.items():
            for k in KEYS:
                entry[k].save(sketches / f"{name}.{k}.json", sketch=True)


def load_stats(root: str | Path) -> dict[str, Any]:
    """``meta/abot_stats.json`` of a UniACT dataset with NormStats objects in place of the dicts.

    Raises:
        FileNotFoundError: the file is missing (not a UniACT dataset).
    """
    return load_stats_file(Path(root) / "meta" / "abot_stats.json")


def load_stats_file(path: str | Path) -> dict[str, Any]:
    """:func:`load_stats` of the file itself (a checkpoint keeps a copy)."""
    d = json.loads(Path(path).read_text())
    q = tuple(d["quantiles"])

    def unpack(e: dict[str, Any]) -> dict[str, Any]:
        return {k: (NormStats.from_dict(v, q) if k in KEYS else v) for k, v in e.items()}

    return {
        "quantiles": list(q),
        "datasets": {n: unpack(e) for n, e in d["datasets"].items()},
        "embodiments": {n: unpack(e) for n, e in d["embodiments"].items()},
        "overall": unpack(d["overall"]),
    }
