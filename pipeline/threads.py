"""The learner's intra-op thread count, chosen from the update times it measures.

On a quiet machine more threads make an update faster. Beside other CPU-bound processes the
extra threads lose: each op ends at an OpenMP barrier where the finished threads spin while the
thread they wait for is off its core, and an update then costs several times its CPU time
(docs/performance.md, "A busy machine"). No fixed count is right everywhere, and the load
changes while a run goes on, so the count is measured: every ``period_s`` each candidate runs
for ``probe_s`` of updates, and the fastest is kept until the next probe. A load that starts
between probes can make the kept count 40 times slower (docs/performance.md), so updates that
run ``slowdown`` times slower than the count's probe measured start the next probe at once.
"""

from __future__ import annotations

import logging
import time
from collections import Counter

import torch

log = logging.getLogger(__name__)


class ThreadTuner:
    """Times updates and sets ``torch.set_num_threads`` to the fastest of ``counts``.

    Call order: ``apply()`` once the workers have started (TorchRL's collector changes the
    count when it starts), then ``run(update, batch)`` for every update. One count: fixed.
    The first ``warmup`` updates are not timed (the first batch's checks, a compilation).
    """

    def __init__(self, counts: list[int], probe_s: float = 1.0, period_s: float = 60.0, warmup: int = 20,
                 min_updates: int = 5, slowdown: float = 2.0):
        self.counts = sorted(set(counts), reverse=True)
        self.current = self.counts[0]
        self.probe_s, self.period_s, self.warmup, self.min_updates = probe_s, period_s, warmup, min_updates
        self.slowdown = slowdown
        self.used: Counter[int] = Counter()  # updates run at each count
        self._queue: list[int] = list(self.counts) if len(self.counts) > 1 else []
        self._kept = self.current  # the count kept before the probe under way
        self._seconds: dict[int, float] = {}
        self._window = [0.0, 0]  # seconds and updates of the count being timed, or of the kept one
        self._next_probe = 0.0

    @property
    def probing(self) -> bool:
        """Whether the counts are being timed now (the current one may be a candidate's)."""
        return bool(self._queue)

    def apply(self) -> None:
        torch.set_num_threads(self.current)

    def run(self, update, batch):
        """``update(batch)``, timed."""
        if torch.get_num_threads() != self.current:  # something else set it meanwhile
            self.apply()
        start = time.perf_counter()
        out = update(batch)
        self._record(time.perf_counter() - start)
        return out

    def _record(self, seconds: float) -> None:
        self.used[self.current] += 1
        if self.warmup:
            self.warmup -= 1
            return
        if len(self.counts) < 2:
            return
        self._window[0] += seconds
        self._window[1] += 1
        timed = self._window[0] >= self.probe_s and self._window[1] >= self.min_updates
        if not self._queue:
            if timed:  # the kept count's latest probe_s of updates, against its probe's figure
                mean, self._window = self._window[0] / self._window[1], [0.0, 0]
                if mean > self.slowdown * self._seconds.get(self.current, float("inf")):
                    # just timed: the other counts are probed against it at once
                    self._seconds = {self.current: mean}
                    self._probe([c for c in self.counts if c != self.current])
                    return
            if time.monotonic() >= self._next_probe:
                # The current count first: a probe that keeps it switches nothing.
                self._seconds, self._window = {}, [0.0, 0]
                self._probe([self.current] + [c for c in self.counts if c != self.current])
            return
        if not timed:
            return
        self._seconds[self._queue.pop(0)] = self._window[0] / self._window[1]
        self._window = [0.0, 0]
        if self._queue:
            self._set(self._queue[0])
            return
        best = min(self._seconds, key=self._seconds.get)
        if best != self._kept:
            log.info("learner threads %d -> %d (%s ms an update)", self._kept, best,
                     ", ".join(f"{c}: {1000 * s:.1f}" for c, s in sorted(self._seconds.items())))
        self._set(best)
        self._next_probe = time.monotonic() + self.period_s

    def _probe(self, counts: list[int]) -> None:
        """Time ``counts`` in turn, from the next update on."""
        self._kept, self._queue = self.current, counts
        self._set(counts[0])

    def _set(self, count: int) -> None:
        self.current = count
        self.apply()
