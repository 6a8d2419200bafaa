"""Conversions between rotation representations (see ``abot_core.rotation`` stubs for details)."""

from abot_core._core.rotation import (
    euler_to_rotvec,
    from_rotvec,
    matrix_to_rotvec,
    quat_to_rotvec,
    rot6d_to_rotvec,
    rotvec_continuous,
    rotvec_to_euler,
    rotvec_to_matrix,
    rotvec_to_quat,
    rotvec_to_rot6d,
    to_rotvec,
)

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
