"""The errors both sides raise and catch, the workers' (``collectors/``) and the learner's
(``pipeline/``), and their one-line form. They live here so that ``collectors/`` imports nothing
from ``pipeline/``."""

from __future__ import annotations


class ConfigError(ValueError):
    """A bad configuration value, reported as one line naming the field."""


class WriteLockLost(RuntimeError):
    """The buffer's write lock is held by a process that died (or hangs) holding it."""

    def __init__(self, message: str, pid: int):
        super().__init__(message)
        self.pid = pid


def described(err: BaseException) -> str:
    """``Type: first line of the message``: an exception in a one-line error."""
    return f"{type(err).__name__}: {(str(err).splitlines() or [''])[0]}"
