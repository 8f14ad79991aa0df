"""The errors both sides raise and catch: the workers' (``collectors/``) and the learner's
(``pipeline/``). They live here so that ``collectors/`` imports nothing from ``pipeline/``."""

from __future__ import annotations


class ConfigError(ValueError):
    """A bad configuration value, reported as one line naming the field."""


class WriteLockLost(RuntimeError):
    """The buffer's write lock is held by a process that died (or hangs) holding it."""

    def __init__(self, message: str, pid: int):
        super().__init__(message)
        self.pid = pid
