"""Unified action space helpers: the layout, dual-arm padding, normalisation statistics,
normalisation."""

from abot_core._core.codec import (
    ARM_DIM,
    GRIPPER,
    LEFT,
    POS,
    RIGHT,
    ROT,
    UNIFIED_DIM,
    ActionSpec,
    NormStats,
    from_unified,
    normalize,
    pad_to_dual,
    to_unified,
    unified_state,
    unnormalize,
    unpad_from_dual,
)

# Indices of the unified vector, both arms (left first): the positions, the rotation vectors,
# the grippers.
POS_DIMS = tuple(arm + POS + i for arm in (LEFT, RIGHT) for i in range(3))
ROT_DIMS = tuple(arm + ROT + i for arm in (LEFT, RIGHT) for i in range(3))
GRIPPER_DIMS = (LEFT + GRIPPER, RIGHT + GRIPPER)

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
