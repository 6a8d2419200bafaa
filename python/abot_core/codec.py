"""Unified action space helpers: dual-arm padding, normalisation statistics, normalisation."""

from abot_core._core.codec import (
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

__all__ = [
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
