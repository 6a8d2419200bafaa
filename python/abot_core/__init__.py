"""abot_core: the Rust core of ABot (rotations, pose deltas, URDF forward kinematics).

Submodules: :mod:`abot_core.rotation`, :mod:`abot_core.kinematics`,
:mod:`abot_core.codec`, :mod:`abot_core.fast`. Every function takes numpy
arrays with any leading batch dimensions (float32 or float64, any strides), computes in float64,
and raises :class:`AbotError` (a ``ValueError``) naming the argument and the first bad index.
"""

import os

from abot_core import codec, fast, kinematics, rotation
from abot_core._core import (
    AbotError,
    UrdfError,
    __version__,
    _after_fork_in_child,
    get_parallelism,
    set_parallelism,
)

# Forked children (torch DataLoader workers) cannot use a thread pool the parent started
# (ours or the tokenizers crate's).
os.register_at_fork(after_in_child=_after_fork_in_child)

__all__ = [
    "AbotError",
    "UrdfError",
    "__version__",
    "codec",
    "fast",
    "get_parallelism",
    "kinematics",
    "rotation",
    "set_parallelism",
]
