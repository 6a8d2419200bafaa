"""End-effector pose deltas and URDF forward kinematics.

Step deltas in the end-effector frame: Δp_t = R_tᵀ(p_{t+1} − p_t), ΔR_t = R_tᵀ R_{t+1}; in the
base frame: Δp_t = p_{t+1} − p_t, ΔR_t = R_{t+1} R_tᵀ. ``mode="chunk"`` makes every delta
relative to the first pose of the trajectory. A delta is [Δp (3), Δrotvec (3)]. Arrays follow
the conventions of :mod:`abot_core.rotation`.
"""

from os import PathLike
from typing import Any, Literal, final

import numpy as np
import numpy.typing as npt

__all__ = ["Chain", "delta_eef", "integrate_deltas", "rebase_deltas"]

_Array = npt.NDArray[np.floating[Any]]
_In = npt.ArrayLike
_Frame = Literal["ee", "base"]
_Mode = Literal["step", "chunk"]

def delta_eef(
    pos: _In, rot: _In, *, repr: str, frame: _Frame = "ee", mode: _Mode = "step"
) -> _Array:
    """Deltas (..., T-1, 6) along trajectories of positions ``pos`` (..., T, 3) and rotations
    ``rot`` (..., T, k) given in ``repr`` (see :func:`abot_core.rotation.to_rotvec`).

    Raises:
        AbotError: mismatched leading shapes, T = 0, NaN/inf, invalid rotations, unknown options.
    """

def integrate_deltas(
    pos0: _In,
    rot0: _In,
    deltas: _In,
    *,
    repr: str,
    frame: _Frame = "ee",
    mode: _Mode = "step",
) -> tuple[_Array, _Array]:
    """The inverse of :func:`delta_eef`: poses from start poses ``pos0`` (..., 3), ``rot0``
    (..., k) and ``deltas`` (..., N, 6). Returns positions (..., N+1, 3) and rotation vectors
    (..., N+1, 3), the start pose included."""

def rebase_deltas(
    deltas: _In, rot: _In, *, repr: str, src: _Frame = "base", dst: _Frame = "ee"
) -> _Array:
    """Re-expresses step deltas (..., 6) from frame ``src`` in frame ``dst``, given per delta
    the orientation ``rot`` (..., k) of the pose it starts from: base → ee is
    (R_tᵀ Δp, R_tᵀ Δr). For sources whose actions are base-frame deltas (OSC arms)."""

@final
class Chain:
    """A serial chain of URDF joints from a base link to a tip link."""

    @staticmethod
    def from_urdf(
        path_or_xml: str | PathLike[str],
        base_link: str,
        tip_link: str,
        tcp: tuple[Any, Any] | None = None,
    ) -> Chain:
        """Reads a URDF file (or XML text: a string starting with '<') and builds the chain.

        Revolute, continuous (one angle, not cos/sin), prismatic and fixed joints; joint origin
        xyz/rpy and axis. ``tcp=(xyz, rpy)`` adds a fixed tool offset after the tip link.

        Raises:
            UrdfError: unreadable or malformed file (naming file, element and line), unknown or
                unconnected links, floating/planar/mimic joints on the path.
        """
    @property
    def dof(self) -> int:
        """Number of movable joints."""
    @property
    def joint_names(self) -> list[str]:
        """Movable joints, base to tip: the order of a joint vector."""
    @property
    def limits(self) -> _Array:
        """(dof, 2) [lower, upper]; continuous joints are [-inf, inf]."""
    @property
    def base_link(self) -> str: ...
    @property
    def tip_link(self) -> str: ...
    def fk(self, q: _In) -> _Array:
        """Tip poses (..., 4, 4) in the base frame for joint vectors ``q`` (..., dof).
        Large batches run on all cores without the GIL.

        Raises:
            AbotError: last dim not dof, NaN/inf (naming the first bad configuration).
        """
    def fk_pos_quat(self, q: _In) -> tuple[_Array, _Array]:
        """Tip positions (..., 3) and unit quaternions (..., 4) [x, y, z, w], w >= 0."""
