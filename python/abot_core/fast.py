"""The FAST action tokenizer (DCT + byte-level BPE), compatible with the reference processor."""

from abot_core._core.fast import FastTokenizer

__all__ = ["FastTokenizer"]
