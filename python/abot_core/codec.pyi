"""Unified action space helpers: dual-arm padding, normalisation statistics, normalisation.

The unified action is ``[left 0:7 | right 7:14]``, each arm ``[dx, dy, dz, rx, ry, rz, g]``;
single-arm data fills the right half. Arrays follow the conventions of
:mod:`abot_core.rotation` (any leading dims, float32/float64, new arrays out).
"""

from os import PathLike
from typing import Any, Final, Literal, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "ARM_DIM",
    "GRIPPER",
    "GRIPPER_DIMS",
    "LEFT",
    "POS",
    "POS_DIMS",
    "RIGHT",
    "ROT",
    "ROT_DIMS",
    "UNIFIED_DIM",
    "ActionSpec",
    "NormStats",
    "from_unified",
    "normalize",
    "pad_to_dual",
    "to_unified",
    "unified_state",
    "unnormalize",
    "unpad_from_dual",
]

UNIFIED_DIM: Final[int]
"""Values of a unified action or state (14)."""
ARM_DIM: Final[int]
"""Values per arm (7)."""
LEFT: Final[int]
"""Offset of the left arm's values (0)."""
RIGHT: Final[int]
"""Offset of the right arm's values (7), where single-arm data goes."""
POS: Final[int]
"""Offset of the position (3 values) within an arm (0)."""
ROT: Final[int]
"""Offset of the rotation vector (3 values) within an arm (3)."""
GRIPPER: Final[int]
"""Offset of the gripper within an arm (6)."""
POS_DIMS: Final[tuple[int, ...]]
"""The unified indices of both arms' positions."""
ROT_DIMS: Final[tuple[int, ...]]
"""The unified indices of both arms' rotation vectors."""
GRIPPER_DIMS: Final[tuple[int, int]]
"""The unified indices of both grippers."""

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

    def __new__(
        cls, dim: int, quantiles: tuple[float, ...] | list[float] = (0.01, 0.99)
    ) -> NormStats: ...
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
        d: dict[str, Any], quantiles: tuple[float, ...] | list[float] | None = None
    ) -> NormStats:
        """Reads :meth:`to_dict`'s layout (or a lerobot feature entry). Without
        ``abot_sketch`` the result normalises but cannot be updated or merged. ``quantiles``:
        the levels to read, each required (default: every quantile key present)."""
    def save(self, path: str | PathLike[str], *, sketch: bool = False) -> None:
        """Writes :meth:`to_dict` as JSON."""
    @staticmethod
    def load(
        path: str | PathLike[str], quantiles: tuple[float, ...] | list[float] | None = None
    ) -> NormStats:
        """Reads a file written by :meth:`save` (or a lerobot stats.json feature entry);
        ``quantiles`` as in :meth:`from_dict`."""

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

@final
class ActionSpec:
    """What each value of a source's action and state vectors means, validated.

    Layout (TOML shown; JSON and dicts take the same keys)::

        action_dim = 7
        state_dim = 8
        ignore = []                      # action indices the unified space drops
        [[arms]]                         # one or two
        side = "right"                   # single-arm sources: right
        action = { type = "delta", frame = "base", position = [0, 3], rotation = [3, 6],
                   repr = "rotvec", position_scale = 1.0, rotation_scale = 1.0 }
        #  or { type = "absolute", position = [...], rotation = [...], repr = "..." }
        #  or { type = "joints", indices = [0, 7] }          (targets of the state's chain)
        state = { type = "pose", position = [0, 3], rotation = [3, 6], repr = "rotvec" }
        #  or { type = "pose", position = [0, 3], fixed_rotation = [rx, ry, rz] }
        #  or { type = "joints", indices = [0, 7], urdf = "...", base_link = "...",
        #       tip_link = "...", tcp = [x, y, z, roll, pitch, yaw] }
        gripper = { action = 6, state = 6, open = -1.0, closed = 1.0 }
        #  optional state_open / state_closed where the state's scale differs from the action's

    ``position_scale`` is metres and ``rotation_scale`` radians (rotation vectors only) per
    action unit, e.g. 0.05 and 0.5 for robosuite's OSC controller.

    Slices are ``[start, end)``. A rotation absent from a delta or absolute action means no
    rotation is commanded. Every action index must belong to an arm or to ``ignore``.

    Raises:
        AbotError: overlapping slices, a rotation without ``repr`` (or of the wrong width), a
            gripper whose open and closed values coincide, indices beyond the vectors, action
            indices nobody describes, unknown fields, unreadable files.
    """

    @staticmethod
    def load(path: str | PathLike[str]) -> ActionSpec: ...
    @staticmethod
    def from_toml(text: str) -> ActionSpec: ...
    @staticmethod
    def from_json(text: str) -> ActionSpec: ...
    @staticmethod
    def from_dict(d: dict[str, Any]) -> ActionSpec: ...
    def to_toml(self) -> str: ...
    def to_json(self) -> str: ...
    def to_dict(self) -> dict[str, Any]: ...
    def save(self, path: str | PathLike[str]) -> None:
        """Writes TOML or JSON, after the file's extension."""
    @property
    def action_dim(self) -> int: ...
    @property
    def state_dim(self) -> int: ...
    @property
    def mask(self) -> _Mask:
        """The (14,) mask of the unified dims this source fills."""

def to_unified(actions: _In, states: _In, spec: ActionSpec) -> tuple[_Array, _Mask]:
    """Native actions (T, action_dim) and the states (T, state_dim) they were taken in to
    unified actions (T, 14) and the (14,) mask: per arm the end-effector-frame step
    [dx, dy, dz, rx, ry, rz] from the state's pose to the commanded one, and the gripper in
    [0 open, 1 closed]. Joint-space sources go through forward kinematics."""

def unified_state(states: _In, spec: ActionSpec) -> _Array:
    """Absolute end-effector poses (T, 14) per arm in the base frame, [x, y, z, rx, ry, rz, g]."""

def from_unified(unified: _In, states: _In, spec: ActionSpec) -> _Array:
    """Unified actions (T, 14) back to native actions (T, action_dim), given the states each was
    predicted in; ignored indices are 0 and quaternions come out with w >= 0. Joint targets come
    from inverse kinematics seeded at the state's joints: exact for 6-joint arms away from
    singularities; for redundant arms one solution of the family, the one nearest the state.

    Raises:
        AbotError: a pose inverse kinematics cannot reach (naming the row).
    """
