"""Conversions between rotation representations.

Every function takes any leading batch dims, float32 or float64 in any layout (other sequences
are converted to float64), computes in float64 and returns float32 only for float32 input. The
result is a new array; inputs are never modified. Rotation vectors are r = θk with θ ∈ [0, π].
Bad values raise :class:`abot_core.AbotError` (a ValueError) naming the argument and the first
bad index, e.g. ``q[2, 5]: non-finite value NaN at component 1``; wrong dtypes raise TypeError.
"""

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "euler_to_rotvec",
    "from_rotvec",
    "matrix_to_rotvec",
    "quat_to_rotvec",
    "rot6d_to_rotvec",
    "rotvec_to_euler",
    "rotvec_to_matrix",
    "rotvec_to_quat",
    "rotvec_continuous",
    "rotvec_to_rot6d",
    "to_rotvec",
]

_Array = npt.NDArray[np.floating[Any]]
_In = npt.ArrayLike

def quat_to_rotvec(q: _In, *, scalar_first: bool = False) -> _Array:
    """Rotation vectors (..., 3) of quaternions (..., 4), scalar last (x, y, z, w) unless
    ``scalar_first``. Quaternions are normalised; q and -q give the same result.

    Raises:
        AbotError: zero-norm, NaN or inf quaternion; last dim not 4.
    """

def rotvec_to_quat(r: _In, *, scalar_first: bool = False) -> _Array:
    """Unit quaternions (..., 4) of rotation vectors (..., 3); w < 0 when |r| > π, as scipy."""

def matrix_to_rotvec(m: _In) -> _Array:
    """Rotation vectors (..., 3) of matrices (..., 3, 3). A matrix that is not orthonormal
    (scipy 1.17's test: |M Mᵀ - I| > 1e-12 + 1e-5·I anywhere) is projected onto the nearest
    rotation by SVD first.

    Raises:
        AbotError: det(m) <= 0, NaN or inf.
    """

def rotvec_to_matrix(r: _In) -> _Array:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3)."""

def euler_to_rotvec(e: _In, seq: str) -> _Array:
    """Rotation vectors (..., 3) of Euler angles (..., 3) in radians. ``seq`` as scipy: three of
    'xyz' (extrinsic) or 'XYZ' (intrinsic), e.g. 'xyz' (= URDF rpy), 'ZYX', 'zxz'."""

def rotvec_to_euler(r: _In, seq: str) -> _Array:
    """Euler angles (..., 3) in radians: first and third in [-π, π], the second in [0, π]
    (symmetric sequences) or [-π/2, π/2].

    The decomposition reproduces the rotation to round-off everywhere, gimbal lock included.
    Within about 1e-7 rad of gimbal lock only the sum (or difference) of the first and third
    angles is well defined, and how it is split is round-off; scipy instead sets the third angle
    to 0 there (and warns), losing up to 1e-7 rad of accuracy. Angles can therefore differ from
    scipy's near gimbal lock while the rotations agree; exactly at it the third angle is 0.
    """

def rot6d_to_rotvec(x: _In) -> _Array:
    """Rotation vectors (..., 3) of 6-D rotations (..., 6) = [R[:, 0], R[:, 1]], made
    orthonormal by Gram–Schmidt (so raw network outputs are fine).

    Raises:
        AbotError: a zero first column, or a second column parallel to it.
    """

def rotvec_to_rot6d(r: _In) -> _Array:
    """6-D rotations (..., 6) = [R[:, 0], R[:, 1]] (the first two columns of R)."""

def rotvec_continuous(r: _In) -> _Array:
    """Rotation vectors along trajectories ``r`` (..., T, 3) made continuous in time: each row
    becomes the equivalent vector (θ + 2πn) r̂ nearest the row before it. The rotations are
    unchanged but |r| may leave [0, π] — this removes the flips of the canonical form near
    θ = π, where nearby rotations have opposite vectors. Copies.

    Raises:
        AbotError: a shape that is not (..., T, 3), NaN/inf (naming the first bad row).
    """

def to_rotvec(x: _In, repr: str) -> _Array:
    """Rotation vectors (..., 3) of rotations in ``repr``: 'rotvec', 'quat_xyzw', 'quat_wxyz',
    'matrix' (..., 3, 3), 'rot6d' or 'euler_<seq>' (e.g. 'euler_xyz', 'euler_ZYX')."""

def from_rotvec(r: _In, repr: str) -> _Array:
    """Rotations in ``repr`` (see :func:`to_rotvec`) of rotation vectors (..., 3)."""
