"""ABot: one action space for many robots, and the ABot-M0 action expert trained on it."""

from abot_core import __version__

__all__ = ["__version__"]
