"""The FAST action tokenizer (DCT + byte-level BPE), compatible with the reference processor."""

import os

from abot_core._core.fast import FastTokenizer, _after_fork_in_child

# Forked children (torch DataLoader workers) cannot use a thread pool the parent started, and
# fitting or batch coding may have started one (here or inside the tokenizers crate).
os.register_at_fork(after_in_child=_after_fork_in_child)

__all__ = ["FastTokenizer"]
