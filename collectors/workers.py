"""What the training loop drives, whatever the backend: the ``Workers`` interface and its factory."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Protocol, TypeVar

from collectors.envs import CollectionShape
from collectors.rate_limiter import InsertGate

T = TypeVar("T")


class Workers(Protocol):
    """The collectors of one session: started together, restarted together.

    ``batches()`` yields once per batch inserted into the shared buffer; any failure (a dead,
    hung or faulty worker) is raised from it, or from ``push`` / ``check`` / ``on_buffer``, as a
    ``WorkerFailure`` naming the worker.
    """

    num_workers: int

    def batches(self) -> Iterator[None]: ...

    def push(self, weights) -> None:
        """Hand the actor's weights to every worker, without waiting for them to act on them."""

    def check(self) -> None:
        """Raise the failure of any worker seen dead since the last batch."""

    def on_buffer(self, fn: Callable[[], T]) -> T:
        """``fn()``, a read or write of the shared buffer; a lock a worker left held is its failure."""

    def kill(self) -> None:
        """Stop every worker at once, before a restart."""

    def shutdown(self, timeout: float = 10.0) -> None: ...


def start_workers(
    backend: str,
    env_id: str,
    policy,
    replay_buffer,
    gate: InsertGate,
    shape: CollectionShape,
    *,
    fault_dir: Path,
    timeout: float,
    batch_timeout: float,
    finished: Callable[[], bool],
    cpus_per_worker: float = 1.0,
    env_kwargs: dict | None = None,
) -> Workers:
    """The workers of ``backend`` ("process" or "ray"), started and ready.

    Args:
        backend: "process" (TorchRL's multiprocess collector) or "ray" (Ray actors; the learner
            extends the buffer with their batches).
        env_id: the gymnasium id of every worker's envs.
        policy: the exploration policy, a CPU copy holding the current weights.
        replay_buffer: the shared buffer.
        gate: the rate limiter's insert gate, which every batch claims first.
        shape: what the workers collect (how many, envs each, batch size, seed, n-step).
        fault_dir: where process workers leave fault reports.
        timeout: seconds a weight push or buffer write may take (process backend).
        batch_timeout: seconds without a batch (or a start) before the workers count as hung.
        finished: whether the run has every frame, so that a wait for a batch may end.
        cpus_per_worker: Ray's CPUs per actor.
        env_kwargs: the arguments of every worker's env constructors.
    """
    if backend == "ray":
        from collectors.ray_workers import RayWorkers

        return RayWorkers(env_id, policy, replay_buffer, gate, shape, batch_timeout=batch_timeout,
                          cpus_per_worker=cpus_per_worker, env_kwargs=env_kwargs)
    from collectors.processes import ProcessWorkers, make_collector
    from collectors.supervisor import started

    collector = started(
        partial(make_collector, env_id, policy, replay_buffer, shape, fault_dir=fault_dir, timeout=timeout,
                pre_collect_hook=gate, env_kwargs=env_kwargs),
        batch_timeout,
    )
    return ProcessWorkers(collector, fault_dir, batch_timeout, finished=finished, write_lock=replay_buffer.write_lock,
                          gate=gate, timeout=timeout)
