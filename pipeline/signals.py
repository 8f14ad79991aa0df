"""Stopping a run on a signal: the first one ends it cleanly, the next ones wait for its checkpoint."""

from __future__ import annotations

import contextlib
import logging
import signal

log = logging.getLogger("offpolicy")


class Terminated(BaseException):
    """SIGTERM or SIGHUP, raised in the main thread so that the loop ends like on Ctrl-C. Not an
    ``Exception``: code that catches those (dynamo's compiler does) lets it through."""


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP stop the run, from its first worker's start to its summary.

    While ``armed``, the first signal raises (``KeyboardInterrupt`` or ``Terminated``) and
    disarms; while disarmed, a signal is only noted, so that the workers' shutdown, the final
    checkpoint and the summary run to their end. ``code`` is the exit code it asks for.
    """

    CODES = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}
    #: Set by a command whose process exits when the run ends (``offpolicy train``): once a
    #: signal has stopped the run, later ones stay noted to the end, so that a second Ctrl-C
    #: landing after the summary cannot turn the exit code into a traceback or a kill.
    process_ends_with_run = False

    def __init__(self):
        self.code, self.armed, self._previous = 0, True, {}
        self.name = ""  # the first signal's, for the line that says why the run stopped
        self._deferring, self._pending = False, None

    def __enter__(self) -> "StopSignals":
        for signum in self.CODES:
            self._previous[signum] = signal.signal(signum, self._on_signal)
        return self

    def __exit__(self, *exc) -> None:
        if self.code and self.process_ends_with_run:
            return
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def _on_signal(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if not self.armed:
            log.warning("%s: the run is stopping already; it ends after its final checkpoint", name)
            self.code, self.name = self.code or self.CODES[signum], self.name or name
            return
        self.armed, self.code, self.name = False, self.code or self.CODES[signum], name
        stop = KeyboardInterrupt() if signum == signal.SIGINT else Terminated(name)
        if self._deferring:
            self._pending = stop
            return
        raise stop

    @contextlib.contextmanager
    def deferred(self):
        """A signal in this block is raised at its end: an update (optimizer step, target
        update, counter) or a weight push is never cut midway, so a checkpoint written on a
        signal holds a learner whose state and counters agree."""
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False
            if self._pending is not None:
                pending, self._pending = self._pending, None
                raise pending

    def check(self) -> None:
        """Raise for a signal whose exception the code it landed in swallowed (a ``KeyboardInterrupt``
        in TorchRL's collector start-up did not stop the run)."""
        if self.code:
            raise Terminated(f"exit code {self.code}")
