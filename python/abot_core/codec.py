"""Unified action space helpers: dual-arm padding, normalisation statistics, normalisation."""

from abot_core._core.codec import NormStats, normalize, pad_to_dual, unnormalize, unpad_from_dual

__all__ = ["NormStats", "normalize", "pad_to_dual", "unnormalize", "unpad_from_dual"]
