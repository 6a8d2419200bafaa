from abot_core import codec as codec
from abot_core import fast as fast
from abot_core import kinematics as kinematics
from abot_core import rotation as rotation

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

__version__: str

class AbotError(ValueError):
    """Invalid input to an abot_core function: names the argument and the first bad index."""

class UrdfError(AbotError):
    """A URDF that is malformed or lacks the asked-for chain: names the file and the element."""

def set_parallelism(enabled: bool) -> None:
    """Lets batch functions use several threads (rayon, sized by RAYON_NUM_THREADS), or not."""

def get_parallelism() -> bool:
    """Whether batch functions may use several threads (False in a forked child whose parent
    had started the pool)."""

def _after_fork_in_child() -> None: ...
