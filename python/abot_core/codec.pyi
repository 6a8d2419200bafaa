"""Unified action space helpers: dual-arm padding, normalisation statistics, normalisation.

The unified action is ``[left 0:7 | right 7:14]``, each arm ``[dx, dy, dz, rx, ry, rz, g]``;
single-arm data fills the right half. Arrays follow the conventions of
:mod:`abot_core.rotation` (any leading dims, float32/float64, new arrays out).
"""

from os import PathLike
from typing import Any, Literal, final

import numpy as np
import numpy.typing as npt

__all__ = ["NormStats", "normalize", "pad_to_dual", "unnormalize", "unpad_from_dual"]

_Array = npt.NDArray[np.floating[Any]]
_Mask = npt.NDArray[np.bool_]
_In = npt.ArrayLike
_Mode = Literal["min_max", "quantile", "mean_std"]

@final
class NormStats:
    """Per-dimension count, mean, std (population, ddof = 0, as lerobot), min, max and
    quantiles of a stream of rows, accumulated in one pass and mergeable across episodes,
    workers and datasets.

    count, mean, std, min and max pool exactly. Quantiles come from a bounded-memory mergeable
    histogram (2^16 bins per dimension, power-of-two widths): each is within 3.1e-5 of the
    dimension's range of ``numpy.quantile`` on the pooled values (default "linear" method).
    """

    def __init__(self, dim: int, quantiles: tuple[float, ...] | list[float] = (0.01, 0.99)) -> None: ...
    def update(self, x: _In, mask: _Mask | None = None) -> NormStats:
        """Adds rows ``x`` (N, dim); ``mask`` (dim,) or (N, dim), False leaves values out.
        Returns self.

        Raises:
            AbotError: wrong shapes, NaN/inf (naming the first bad row and column), or
                statistics loaded without their sketch.
        """
    def merge(self, other: NormStats) -> NormStats:
        """The pooled statistics of self and other (a new object)."""
    @property
    def dim(self) -> int: ...
    @property
    def quantiles(self) -> list[float]: ...
    def to_dict(self, *, sketch: bool = False) -> dict[str, Any]:
        """lerobot's ``stats.json`` keys — mean, std, min, max, count, q01, q99 (0.5 → q50,
        0.999 → q99.9) — as lists of floats per dimension; with ``sketch`` also
        ``abot_sketch``, the state that later merges need."""
    @staticmethod
    def from_dict(
        d: dict[str, Any], quantiles: tuple[float, ...] | list[float] = (0.01, 0.99)
    ) -> NormStats:
        """Reads :meth:`to_dict`'s layout (or a lerobot feature entry). Without
        ``abot_sketch`` the result normalises but cannot be updated or merged."""
    def save(self, path: str | PathLike[str], *, sketch: bool = False) -> None:
        """Writes :meth:`to_dict` as JSON."""
    @staticmethod
    def load(
        path: str | PathLike[str], quantiles: tuple[float, ...] | list[float] = (0.01, 0.99)
    ) -> NormStats:
        """Reads a file written by :meth:`save` (or a lerobot stats.json feature entry)."""

def normalize(
    x: _In, stats: NormStats, mode: _Mode = "min_max", mask: _Mask | None = None, clip: bool = False
) -> _Array:
    """Normalised ``x`` (..., dim): "min_max" maps [min, max] to [-1, 1], "quantile" maps
    [q01, q99] to [-1, 1] (clipped with ``clip``), "mean_std" gives (x - mean) / std.
    Dimensions with zero range map to 0, never NaN or inf; masked (False) dimensions stay 0."""

def unnormalize(
    x: _In, stats: NormStats, mode: _Mode = "min_max", mask: _Mask | None = None, clip: bool = False
) -> _Array:
    """The inverse of :func:`normalize` with the same arguments: zero-range dimensions return
    their constant value, masked dimensions 0."""

def pad_to_dual(x: _In, arm: Literal["left", "right"] = "right") -> tuple[_Array, _Mask]:
    """One arm's values (..., 7) in the unified layout (..., 14), zeros in the other half, and
    the (14,) mask of the dims that carry data."""

def unpad_from_dual(x: _In, arm: Literal["left", "right"] = "right") -> _Array:
    """The inverse of :func:`pad_to_dual`: the arm's half (..., 7) of ``x`` (..., 14)."""
