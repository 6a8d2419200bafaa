"""ABot: one action space for many robots, and the ABot-M0 action expert trained on it."""

__version__ = "0.1.0"
