"""Telling which worker failed and why; bounded waits on the workers.

In TorchRL 0.14.1, a dead worker makes the collector's iterator raise a bare
``RuntimeError`` (and terminate the healthy workers), and ``update_policy_weights_`` to a dead
worker waits for its acknowledgment forever. The learner turns both into a ``WorkerFailure``
that names the worker and its original exception, then restarts the collector.
"""

from __future__ import annotations

import multiprocessing
import queue
import signal
import time
from pathlib import Path

from torchrl.weight_update import SharedMemWeightSyncScheme

from collectors.errors import described
from collectors.guard import FATAL, read_faults


class WorkerFailure(RuntimeError):
    """A worker died, hung, or reported a fault (``worker`` −1: all of them hung). ``fault`` is its
    report, when it wrote one; ``startup``: it happened before the workers were all up."""

    def __init__(self, worker: int, reason: str, fault: dict | None = None, startup: bool = False):
        self.worker, self.reason, self.fault, self.startup = worker, reason, fault, startup
        self.detected_at = time.time()
        detail = f": {fault['type']}: {fault['message']}" if fault else ""
        super().__init__(f"{reason if worker < 0 else f'worker {worker} {reason}'}{detail}")

    def record(self) -> dict:
        """What summary.json keeps of it: who, how, and when it was seen."""
        fault = self.fault or {}
        return {"worker": self.worker, "reason": self.reason, "type": fault.get("type"),
                "message": fault.get("message"), "startup": self.startup, "detected_at": self.detected_at}

    @property
    def fatal(self) -> bool:
        """Bad data or a bad action repeats after a restart: such a fault stops the run."""
        return self.fault is not None and self.fault["type"] in FATAL


def describe_exit(exitcode: int) -> str:
    if exitcode < 0:
        return f"was killed by {signal.Signals(-exitcode).name}"
    return f"exited with code {exitcode}"


def find_failure(collector, fault_dir: Path) -> WorkerFailure | None:
    """The first worker that is dead, with its fault report; None if all are alive.

    TorchRL closes the healthy workers it terminates after a failure, so a closed process
    is not the culprit.
    """
    for worker in range(len(getattr(collector, "procs", []))):
        failure = exit_of(collector, fault_dir, worker)
        if failure is not None:
            return failure
    return None


def exit_of(collector, fault_dir: Path, worker: int) -> WorkerFailure | None:
    """How worker ``worker`` died, with its fault report; None while it runs (or once TorchRL closed it)."""
    proc = collector.procs[worker]
    if proc._closed or proc.exitcode is None:
        return None
    faults = read_faults(fault_dir, worker)
    return WorkerFailure(worker, describe_exit(proc.exitcode), faults[-1] if faults else None)


class _NoBatch(Exception):
    """Raised by SIGALRM inside TorchRL's wait; TorchRL may catch it and raise its own error."""

    fired = False


def _no_batch(signum, frame):
    _NoBatch.fired = True
    raise _NoBatch()


#: How often a wait for a batch looks at the run's end and at its deadline.
TICK_S = 1.0


def supervised(collector, fault_dir: Path, batch_timeout: float, finished=lambda: False, stuck=lambda: None):
    """Iterate ``collector``, raising a ``WorkerFailure`` in place of TorchRL's bare error, and
    when no batch arrives within ``batch_timeout`` s (TorchRL waits forever on live but hung
    workers). Each second of a wait, SIGALRM asks ``finished()``: true once the run has all its
    frames (the callback then lets the workers go), when sync workers may wait for a round the
    gate no longer admits, and the iteration ends. It asks ``stuck()`` too: a ``WorkerFailure``
    for a live worker known to hold up the others, which ends the wait sooner. Only a look that
    ends the wait raises, and only inside it, so this runs in the main thread."""
    batches = iter(collector)
    cut = ""  # why the alarm ended the wait: "finished" or "hung"
    waiting, deadline = False, 0.0
    dead: WorkerFailure | None = None  # a worker dead when the wait was cut: the culprit, not a hang

    def tick(signum, frame):
        nonlocal cut, waiting, dead
        if not waiting:
            return
        if finished():
            cut = "finished"
        elif (dead := stuck()) is not None:
            cut = "hung"
        elif time.monotonic() >= deadline:
            cut, dead = "hung", find_failure(collector, fault_dir)
        else:
            return
        waiting = False  # once: TorchRL's shutdown on the way out is not cut again
        raise _NoBatch()

    previous = signal.signal(signal.SIGALRM, tick)
    interval = min(TICK_S, batch_timeout)
    try:
        while True:
            cut, deadline = "", time.monotonic() + batch_timeout
            waiting = True
            signal.setitimer(signal.ITIMER_REAL, interval, interval)
            try:
                batch = next(batches)
            except StopIteration:
                return
            # TorchRL may turn the alarm's into its own RuntimeError; after a worker died, its
            # clean-up raises ValueError closing a SIGSTOPped one (a SIGTERM waits on it).
            except (RuntimeError, ValueError, _NoBatch) as err:
                waiting = False
                if cut == "hung":  # the workers TorchRL kills on the way out did not die by themselves
                    raise (dead or WorkerFailure(-1, f"no worker delivered a batch within {batch_timeout:g} s")) from None
                failure = find_failure(collector, fault_dir)
                if failure is not None:
                    raise failure from err
                if cut == "finished":
                    return
                raise
            finally:
                waiting = False
                signal.setitimer(signal.ITIMER_REAL, 0)
            yield batch
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def started(make, timeout: float):
    """``make()``, a collector's constructor, which spawns the workers and waits for each to
    report it is ready, as a ``WorkerFailure`` when a worker dies then or none reports within
    ``timeout`` s (TorchRL waits forever on a stopped one). The processes it spawned are killed
    on any exit but success, a Ctrl-C included. Cut by SIGALRM, so this runs in the main thread."""
    before = set(multiprocessing.active_children())
    previous = signal.signal(signal.SIGALRM, _no_batch)
    _NoBatch.fired = False
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        return make()
    except BaseException as err:
        signal.setitimer(signal.ITIMER_REAL, 0)
        spawned = [proc for proc in multiprocessing.active_children() if proc not in before]
        for proc in spawned:
            proc.kill()
        for proc in spawned:
            proc.join(timeout=5)
        if _NoBatch.fired:
            raise WorkerFailure(-1, f"the workers did not start within {timeout:g} s", startup=True) from None
        if not isinstance(err, Exception):  # Ctrl-C, SIGTERM
            raise
        raise WorkerFailure(-1, f"the workers failed to start ({described(err)})", startup=True) from err
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def check_workers(collector, fault_dir: Path) -> None:
    """Raise a ``WorkerFailure`` if a worker is dead: called after every update, so a failure is
    seen at once even while the learner is busy (a ``waitpid`` per worker, microseconds)."""
    failure = find_failure(collector, fault_dir)
    if failure is not None:
        raise failure


def push_weights(collector, weights, fault_dir: Path) -> None:
    """``update_policy_weights_``, never to a dead worker and never waiting past the timeout."""
    check_workers(collector, fault_dir)
    try:
        collector.update_policy_weights_(weights)
    except WorkerFailure as hung:  # a worker that died meanwhile is named as such
        raise find_failure(collector, fault_dir) or hung from None


class BoundedWeightSync(SharedMemWeightSyncScheme):
    """TorchRL's shared-memory weight push (an in-place copy, then a notice to each worker),
    whose wait for the workers' acknowledgments gives up after ``timeout`` seconds."""

    def __init__(self, timeout: float):
        super().__init__(strategy="tensordict", sync=True)
        self.timeout = timeout

    def __del__(self) -> None:
        """Nothing: ``shutdown_collector`` shuts the learner's scheme down explicitly.

        TorchRL's ``__del__`` calls ``shutdown()``, which puts "stop" into every worker's
        instruction queue. In a worker that failed during start-up, collecting its unpickled
        copy started a ``Queue.put`` feeder thread from inside garbage collection, and the worker
        deadlocked instead of exiting (py-spy: ``WeightSyncScheme.__del__`` → ``shutdown`` →
        ``Queue.put`` → ``Thread.start``), so the learner waited on its start-up message forever.
        """

    def _wait_for_ack(self, worker_ids=None, timeout=None) -> None:
        if worker_ids is None:
            worker_ids = list(self._ack_queues)
        elif isinstance(worker_ids, int):
            worker_ids = [worker_ids]
        timeout = self.timeout if timeout is None else min(timeout, self.timeout)
        deadline = time.monotonic() + timeout
        for worker in worker_ids:
            try:
                self._ack_queues[worker].get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise WorkerFailure(worker, f"did not acknowledge a weight push within {timeout:g} s") from None
