"""The TorchRL multiprocess collector whose workers write straight into the shared buffer, and the
handle the training loop drives it through (the Ray backend offers the same one)."""

from __future__ import annotations

import logging
import os
import signal
from pathlib import Path

import numpy as np
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import ReplayBuffer

from collectors.envs import CollectionShape, WorkerSpec, env_factory, reads_episode_starts
from collectors.nstep import NStepReturns
from collectors.supervisor import BoundedWeightSync, WorkerFailure, check_workers, exit_of, push_weights, supervised
from collectors.errors import WriteLockLost
from collectors.warm import wait_ready, warm_up

log = logging.getLogger("offpolicy")


def make_collector(
    env_id: str,
    policy: TensorDictModuleBase,
    replay_buffer: ReplayBuffer,
    shape: CollectionShape,
    *,
    fault_dir: Path,
    timeout: float = 5.0,
    pre_collect_hook=None,
    env_kwargs: dict | None = None,
):
    """``shape.workers`` processes, each stepping ``shape.envs_per_worker`` batched envs; forked
    from a warm fork server, or spawned (``shape.start_method``: ``collectors/warm.py``). Called
    inside ``collectors.warm.start_method(shape.start_method)``, the context the buffer's locks
    were made in too: TorchRL starts its workers with the global start method.

    Args:
        env_id: the gymnasium id each worker makes its envs from.
        policy: the exploration policy, a CPU copy the workers receive weights for.
        replay_buffer: the shared buffer every worker extends itself.
        shape: workers, envs per worker, frames per batch, sync, warm-up, seed, NaN policy.
        fault_dir: where a crashing worker leaves its report for the learner.
        timeout: seconds a weight push or a buffer write may take before the worker counts as hung.
        pre_collect_hook: run in the worker before each batch (the rate limiter's gate).
        env_kwargs: the arguments of the env constructors (``gymnasium.make(env_id, **env_kwargs)``).

    Iterating the collector yields once per batch handed to the loop (every worker's, when
    ``sync``). That alone does not bound collection: an async worker whose queue slot is taken
    collects and inserts again on every queue timeout, so ``pre_collect_hook`` (the rate
    limiter's gate, run in the worker before each batch) is what holds the workers back.
    ``policy`` must be a CPU copy of the trained actor; its weights move only through
    ``update_policy_weights_``, a shared-memory copy whose acknowledgments wait ``timeout`` s at
    most. Each worker's envs report faults into ``fault_dir``. With ``shape.n_step`` > 1 each
    worker turns its rollouts into n-step transitions itself (``NStepReturns``, its own copy).
    """
    parent_pid = warm_up(shape.start_method)
    wait_ready(shape.start_method)
    env_fns = [
        env_factory(
            env_id, shape.envs_per_worker,
            WorkerSpec(worker, fault_dir, shape.non_finite, parent_pid, shape.nice, shape.share_model,
                       learner_pid=os.getpid(), seed=worker_seed(shape.seed, worker), environ=dict(os.environ)),
            reads_episode_starts(policy), env_kwargs,
        )
        for worker in range(shape.workers)
    ]
    collector = Collector(
        env_fns,
        policy,
        num_collectors=shape.workers,
        sync=shape.sync,
        backend="process",
        frames_per_batch=shape.frames_per_batch * (shape.workers if shape.sync else 1),
        total_frames=-1,
        init_random_frames=shape.init_random_frames,
        replay_buffer=replay_buffer,
        postproc=NStepReturns(shape.n_step, shape.gamma, held=replay_buffer.held) if shape.n_step > 1 else None,
        device=None,  # everything is on CPU already; "cpu" casts every step's TensorDict
        pre_collect_hook=pre_collect_hook,
        weight_sync_schemes={"policy": BoundedWeightSync(timeout)},
        auto_register_policy_transforms=False,  # the envs track episode starts exactly when the policy reads them
    )
    collector.set_seed(shape.seed)
    return collector


def worker_seed(seed: int, worker: int) -> int:
    """Worker ``worker``'s own random seed (its warm-up actions, its exploration noise) in a
    session seeded ``seed``."""
    return int(np.random.SeedSequence([seed, worker]).generate_state(1)[0])


#: By start method, the CPU seconds one worker takes to start (its envs and policy built; for
#: spawn, a fresh interpreter's imports first) and the wall seconds before the first is ready
#: (for the fork server, its own imports when it is not running yet): docs/reliability.md,
#: "Worker start-up".
START_COST_S = {"spawn": (9.2, 8.0), "forkserver": (0.1, 3.0)}


def startup_estimate_s(workers: int, cores: int, start: str) -> float:
    """Seconds ``workers`` workers take to report ready on ``cores`` cores: they start
    together, so past one per core they share the cores' time."""
    cpu_s, first_s = START_COST_S[start]
    return max(first_s, cpu_s * workers / max(1, cores))


def most_workers(timeout: float, cores: int, start: str) -> int:
    """The most workers that start within ``timeout`` s."""
    cpu_s, first_s = START_COST_S[start]
    return int(timeout * cores / cpu_s) if timeout >= first_s else 0


#: Seconds the workers get to stop at a run's end or before a restart. A worker asked to close
#: has sent its last batch into the buffer and has nothing left to write: TorchRL SIGTERMs one
#: still alive at 80% of this and SIGKILLs it at 95%.
SHUTDOWN_S = 3.0


def shutdown_collector(collector, timeout: float = SHUTDOWN_S) -> None:
    """Stop the workers within ``timeout`` s, then the weight-sync schemes; a worker that had to
    be signalled is logged.

    TorchRL 0.14.1's ``shutdown()`` leaves its schemes to ``__del__``, whose ``Queue.put`` starts
    a feeder thread from inside garbage collection: that deadlocked a process here (py-spy:
    ``WeightSyncScheme.__del__`` → ``SharedMemWeightSyncScheme.shutdown`` → ``Thread.start``).
    """
    procs = list(getattr(collector, "procs", ()))
    running = [worker for worker, proc in enumerate(procs) if not proc._closed and proc.is_alive()]
    collector.shutdown(timeout=timeout)
    for worker in running:
        proc = procs[worker]
        code = None if proc._closed else proc.exitcode
        if code is None or code < 0:
            how = "still alive" if code is None else f"ended by {signal.Signals(-code).name}"
            log.warning("worker %d was still running %.1f s after being asked to stop: %s", worker,
                        0.8 * timeout, how)
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        scheme.shutdown()


class ProcessWorkers:
    """The training loop's handle on the process backend: batches, pushes, failure checks, stop.

    ``batches()`` yields once per batch a worker has inserted into the shared buffer itself.
    """

    def __init__(self, collector, fault_dir: Path, batch_timeout: float, finished=lambda: False, write_lock=None,
                 gate=None, timeout: float = 5.0):
        self.collector, self.fault_dir, self.batch_timeout = collector, fault_dir, batch_timeout
        self.finished, self.write_lock, self.gate, self.timeout = finished, write_lock, gate, timeout
        self.num_workers = collector.num_workers
        # Each worker's pid, read while they run: TorchRL's clean-up closes a process, and its pid goes with it.
        self.pids = [proc.pid for proc in collector.procs]

    def batches(self):
        try:
            yield from supervised(self.collector, self.fault_dir, self.batch_timeout, self.finished, self._stuck)
        except WorkerFailure as failure:
            raise self._blocker_of(failure) or failure from None

    def _blocker_of(self, failure: WorkerFailure) -> WorkerFailure | None:
        """The holder of the buffer's write lock, when it caused ``failure``: a worker SIGSTOPped
        mid-write hangs, its peer's extend gives up after ``collector.timeout_s`` and exits, and
        TorchRL's clean-up then kills the stopped one, so the first dead worker is a waiter, or
        the writer killed by that clean-up. An env's own fault report is its own cause."""
        if failure.fault is not None:
            return None
        return self._write_blocker()

    def _write_blocker(self) -> WorkerFailure | None:
        """The worker holding the buffer's write lock, where it holds up the others: it has held
        it for over ``timeout`` s (stopped, hung, or killed since), or it died holding it (named
        by its own exit, not the peer that then gave up waiting)."""
        holder = self.write_lock.holder if self.write_lock is not None else 0
        if holder not in self.pids:
            return None
        worker = self.pids.index(holder)
        if self.write_lock.held_too_long(self.timeout) == holder:
            return WorkerFailure(worker, f"held the replay buffer's write lock for over {self.timeout:g} s (pid {holder}: "
                                         "stopped, hung or killed mid-write), holding up the other workers")
        return exit_of(self.collector, self.fault_dir, worker)

    def _stuck(self) -> WorkerFailure | None:
        """The worker that has held the insert gate's lock, or the buffer's write lock, for over
        ``timeout`` s: stopped inside a claim or a write, it holds up every other worker, and no
        batch would come."""
        holder = self.gate.held_too_long(self.timeout) if self.gate is not None else 0
        if holder in self.pids:
            return WorkerFailure(self.pids.index(holder), f"held the insert gate's lock for over {self.timeout:g} s "
                                                          f"(pid {holder}: stopped or hung inside a claim), holding up the other workers")
        return self._write_blocker()

    def push(self, weights) -> None:
        push_weights(self.collector, weights, self.fault_dir)

    def check(self) -> None:
        check_workers(self.collector, self.fault_dir)

    def on_buffer(self, fn):
        """``fn()``; a write lock left behind by a dead (or hung) worker is that worker's failure."""
        try:
            return fn()
        except WriteLockLost as lost:
            blocker = self._write_blocker()  # before a peer that gave up waiting on it is seen dead
            if blocker is not None:
                raise blocker from None
            self.check()
            worker = self.pids.index(lost.pid) if lost.pid in self.pids else -1
            raise WorkerFailure(worker, f"blocked the replay buffer ({lost})") from None

    def kill(self) -> None:
        """SIGKILL every worker still alive: before a restart, so that TorchRL's shutdown never
        waits on a stopped one (a SIGTERM stays pending on a SIGSTOPped process)."""
        for proc in self.collector.procs:
            if not proc._closed and proc.is_alive():
                proc.kill()

    def shutdown(self, timeout: float = SHUTDOWN_S) -> None:
        shutdown_collector(self.collector, timeout)
