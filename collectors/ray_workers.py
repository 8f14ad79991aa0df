"""The collectors as Ray actors (``collector.backend=ray``): TorchRL's ``RayCollector`` builds
them, the learner drives them and extends its own replay buffer with what they return.

TorchRL 0.14.1's ``RayCollector`` falls short in three ways, so only its actors
are used and the loop over them is offpolicy's:

- its iterators loop ``while collected_frames < total_frames``: with ``total_frames=-1`` (an
  endless collector, which a rate-limited learner needs) they hand out one batch per actor and
  stop; ``start()`` with a Ray-hosted buffer stalls the same way;
- it waits on ``ray.wait`` without a timeout, so one hung actor blocks the learner forever;
- after ``ray.shutdown()``, its ``__del__`` starts a new local Ray instance (Ray's auto-connect),
  which hung the process's exit: ``RAY_ENABLE_AUTO_CONNECT=0`` turns that off.

One ``next()`` per actor is in flight at a time, claimed from the same insert gate that the
process workers use, so the rate limiter and ``total_frames`` bound the actors as they bound the
processes. Weights travel through Ray's object store: one ``ray.put`` per push, applied by each
actor between two batches, never waited on.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
import traceback
import warnings

os.environ.setdefault("RAY_ENABLE_AUTO_CONNECT", "0")

import ray  # noqa: E402
from ray.exceptions import RayActorError  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.collectors.distributed import RayCollector  # noqa: E402

from collectors.envs import CollectionShape, WorkerSpec, env_factory, reads_episode_starts  # noqa: E402
from collectors.nstep import NStepReturns  # noqa: E402
from collectors.supervisor import WorkerFailure  # noqa: E402
from collectors.errors import ConfigError  # noqa: E402


@contextlib.contextmanager
def ray_runtime(address: str, num_cpus: int):
    """Join the cluster at ``address``, or start a local one with ``num_cpus`` CPUs; shut it down
    (or disconnect) on the way out, whatever ends the run."""
    if address:
        _check_reachable(address)
        try:
            ray.init(address=address, log_to_driver=False)
        except ConnectionError as err:
            raise ConfigError(f"ray.address: no Ray cluster reachable at {address!r} ({str(err).splitlines()[0]})") from None
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Ray retries an unreachable ``host:port`` for minutes: a TCP connection tells at once.
    (``auto`` fails at once by itself when no cluster runs on this machine.)"""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout).close()
    except OSError as err:
        raise ConfigError(f"ray.address: no Ray cluster reachable at {address!r} ({err})") from None


def _check_cpus(workers: int, cpus_per_worker: float) -> None:
    """Ray leaves an actor it cannot place pending forever: say so before asking for it."""
    total = ray.cluster_resources().get("CPU", 0.0)
    if workers * cpus_per_worker > total:
        raise ConfigError(
            f"ray.cpus_per_worker: {workers} actors × {cpus_per_worker:g} CPUs need {workers * cpus_per_worker:g}, "
            f"the Ray cluster has {total:g} (collector.workers, ray.num_cpus)"
        )


class FaultReportingCollector(Collector):
    """TorchRL's collector, returning a fault report where a batch fails instead of raising.

    Ray 2.61 crashed the actor while storing the exception of a failed ``next()`` here
    (``TypeError`` in ``store_task_errors``): the learner saw only "actor died", never the env's
    error.
    """

    def next(self):
        try:
            return super().next()
        except Exception as err:
            return {"type": type(err).__name__, "message": str(err), "traceback": traceback.format_exc()}


class RayWorkers:
    """``workers`` actors, each a TorchRL ``Collector`` over ``envs_per_worker`` envs.

    ``batches()`` yields once per batch it has inserted into ``replay_buffer``: one actor's at a
    time, or every actor's together when ``sync``. With ``shape.n_step`` > 1 the learner turns
    each actor's batches into n-step transitions, one ``NStepReturns`` per actor.
    """

    def __init__(
        self, env_id: str, policy, replay_buffer, gate, shape: CollectionShape, *, batch_timeout: float, cpus_per_worker: float,
        env_kwargs: dict | None = None,
    ):
        self.replay_buffer, self.gate, self.sync = replay_buffer, gate, shape.sync
        self.batch_timeout = batch_timeout
        self.num_workers = shape.workers
        _check_cpus(shape.workers, cpus_per_worker)
        env_fns = [
            env_factory(
                env_id, shape.envs_per_worker, WorkerSpec(worker, None, shape.non_finite, share_model=shape.share_model),
                reads_episode_starts(policy), env_kwargs,
            )
            for worker in range(shape.workers)
        ]
        with warnings.catch_warnings():  # about random frames in async mode: each actor takes its share
            warnings.filterwarnings("ignore", message="async distributed data collection with init_random_frames")
            self.collector = RayCollector(
                env_fns,
                policy,
                collector_class=FaultReportingCollector,
                frames_per_batch=shape.frames_per_batch * (shape.workers if shape.sync else 1),
                total_frames=-1,
                init_random_frames=shape.init_random_frames,
                sync=shape.sync,
                remote_configs={"num_cpus": cpus_per_worker},
                weight_sync_schemes={},  # weights go through push(), below
                collector_kwargs={"auto_register_policy_transforms": False},  # as the process backend's
            )
        self.actors = list(self.collector.remote_collectors)
        self._seed(shape.seed)
        self.pending: dict = {}  # the ref of each batch in flight -> (its worker, when it was asked for)
        self.windows = [
            NStepReturns(shape.n_step, shape.gamma, held=replay_buffer.held) if shape.n_step > 1 else None
            for _ in range(shape.workers)
        ]

    def _seed(self, seed: int) -> None:
        """``RayCollector.set_seed``, each actor seeded after the previous one, as TorchRL does,
        with a bounded wait: an actor Ray cannot place would otherwise block here forever.

        Each actor's collector is reset after its seed: seeding resets the gymnasium envs, and
        TorchRL's collector would start from the observation of its earlier reset, so that its
        first transition joined two episodes (seen with n-step windows, tests/test_ray.py)."""
        for worker, actor in enumerate(self.actors):
            seed = self._starting(worker, actor.set_seed.remote(seed), "start")
            self._starting(worker, actor.reset.remote(), "reset")

    def _starting(self, worker: int, ref, what: str):
        """The value of a start-up call, waited for ``batch_timeout`` at most."""
        if not ray.wait([ref], timeout=self.batch_timeout)[0]:
            raise WorkerFailure(worker, f"did not {what} within {self.batch_timeout:g} s", startup=True)
        return self._fetch(worker, ref)

    def batches(self):
        while True:
            self._ask()
            if not self.pending:
                return  # the gate admits no more: total_frames reached
            for worker, batch in self._wait(len(self.pending) if self.sync else 1):
                windows = self.windows[worker]
                self.replay_buffer.extend(batch if windows is None else windows(batch))
            yield

    def _ask(self) -> None:
        """A batch from each idle actor, as far as the gate admits."""
        busy = {worker for worker, _ in self.pending.values()}
        if self.sync and busy:
            return
        for worker, actor in enumerate(self.actors):
            if worker not in busy and self.gate.try_claim():
                self.pending[actor.next.remote()] = (worker, time.monotonic())

    def _wait(self, count: int) -> list:
        deadline = min(asked for _, asked in self.pending.values()) + self.batch_timeout
        ready, _ = ray.wait(list(self.pending), num_returns=count, timeout=max(0.0, deadline - time.monotonic()))
        if len(ready) < count:
            late = min(self.pending.values(), key=lambda entry: entry[1])[0]
            raise WorkerFailure(late, f"delivered no batch within {self.batch_timeout:g} s")
        return [self._get(ref) for ref in ready]

    def _get(self, ref) -> tuple:
        """(the worker, its batch)."""
        worker, _ = self.pending.pop(ref)
        batch = self._fetch(worker, ref)
        if isinstance(batch, dict):  # the env (or the policy) raised inside the actor
            raise WorkerFailure(worker, "raised", batch)
        return worker, batch

    def _fetch(self, worker: int, ref):
        """The value of a ref ``ray.wait`` found ready: at once, or the actor's death."""
        try:
            return ray.get(ref)
        except RayActorError as err:
            raise WorkerFailure(worker, f"died (Ray: {str(err).splitlines()[0]})") from None

    def push(self, weights) -> None:
        """Hand the weights to every actor; each applies them after its current batch."""
        weights_ref = ray.put(weights)
        for actor in self.actors:
            actor.update_policy_weights_.remote(weights_ref)

    def check(self) -> None:
        """A failed actor is seen at its next batch: nothing to poll in between."""

    def on_buffer(self, fn):
        return fn()  # only the learner writes the buffer

    def kill(self) -> None:
        """Before a restart: the actors stop at once, whatever they are doing."""
        for actor in self.actors:
            ray.kill(actor)

    def shutdown(self, timeout: float = 10.0) -> None:
        """Kill the actors (a batch in flight is dropped: it never reached the buffer)."""
        self.pending.clear()
        self.collector.shutdown(timeout=timeout)
