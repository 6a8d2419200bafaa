"""End-effector pose deltas and URDF forward kinematics."""

from abot_core._core.kinematics import Chain, delta_eef, integrate_deltas, rebase_deltas

__all__ = ["Chain", "delta_eef", "integrate_deltas", "rebase_deltas"]
