"""The shared replay buffer: a memory-mapped TensorDict storage under the run folder.

Workers extend it themselves (each one opens the same files); the learner samples it.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import time
from pathlib import Path

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer, TensorDictPrioritizedReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from collectors.errors import WriteLockLost
from collectors.nstep import episode_ends

#: The keys whose non-finite values keep a transition out of the buffer.
CHECKED_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"))


class OwnedLock:
    """A process-shared lock that knows its holder, so a waiter never waits on a dead one.

    TorchRL's shared buffer guards every extend and sample with a plain ``multiprocessing.Lock``:
    a worker SIGKILLed mid-extend holds it forever, and the learner's next ``sample()`` hangs.
    Here a waiter polls, and raises ``WriteLockLost`` once the holder's pid is dead (or after
    ``timeout``, when the holder hangs); the learner then restarts the workers with a new lock.
    """

    def __init__(self, timeout: float):
        self._lock = multiprocessing.Lock()
        self._owner = multiprocessing.Value("i", 0, lock=False)
        self._since = multiprocessing.Value("d", 0.0, lock=False)  # time.monotonic(): one clock for every process
        self.timeout = timeout
        self.learner_pid = os.getpid()  # it holds the lock through a checkpoint: never a hang

    def __enter__(self):
        # A hang is the holder's time, not this wait's: behind a long checkpoint of the
        # learner's, the worker that takes the lock next has its own ``timeout``.
        start = time.monotonic()
        while not self._lock.acquire(timeout=0.2):
            owner = self.holder
            if owner and not _alive(owner):
                raise WriteLockLost(f"the replay buffer's write lock is held by pid {owner}, which is gone", owner)
            unowned_too_long = not owner and time.monotonic() - start > self.timeout  # taken, its pid not yet set
            if self.held_too_long(self.timeout) or unowned_too_long:
                raise WriteLockLost(
                    f"the replay buffer's write lock has been held by pid {owner or '?'} for over {self.timeout:g} s", owner
                )
        self._since.value = time.monotonic()
        self._owner.value = os.getpid()
        return self

    def __exit__(self, *exc):
        self._owner.value = 0
        self._lock.release()

    @property
    def holder(self) -> int:
        """The pid that holds the lock, 0 when it is free."""
        return self._owner.value

    def held_too_long(self, timeout: float) -> int:
        """The pid that has held the lock for over ``timeout`` s (a writer stopped or hung
        mid-write, or killed since), 0 if none; the learner, which holds it through a
        checkpoint, never counts."""
        owner, since = self._owner.value, self._since.value
        if not owner or owner == self.learner_pid or time.monotonic() - since <= timeout:
            return 0
        return owner


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs; a zombie (a dead worker not yet joined) counts as dead."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: signal 0 only tells whether the pid exists
        try:
            os.kill(pid, 0)
            return True
        except ProcessLookupError:
            return False


class FrameReplayBuffer(ReplayBuffer):
    """Stores single frames: a worker with batched envs hands its rollout over as [envs, time].

    A single-process TorchRL ``Collector`` given this buffer hands its rollout over as a lazy
    stack of per-step TensorDicts, whose flattening unbinds it into one TensorDict per frame; it
    is stacked densely first, one stack per key
    (``docs/results/component-costs-2026-12-13-to-15.md`` has the figures).
    The multiprocess workers already stack densely.

    Transitions with a non-finite observation, action or reward never enter: they are dropped
    and counted (``collector.non_finite=drop``; under the default, a worker stops first).
    Frames an n-step window holds back are counted in ``held``.
    """

    def __init__(self, *args, lock_timeout: float = 5.0, n_step: int = 1, **kwargs):
        self.n_step = n_step  # the steps its transitions span, for the checkpoint's schema
        self.dropped = multiprocessing.Value("q", 0)
        self.held = multiprocessing.Value("q", 0)
        self.lock_timeout = lock_timeout
        super().__init__(*args, **kwargs)

    @property
    def write_lock(self) -> OwnedLock:
        """Held, no worker can write: what a consistent checkpoint needs."""
        return self._write_lock

    @property
    def frames_seen(self) -> int:
        """Frames the workers collected: those written, those dropped, and those an n-step
        window holds back (or held when its worker stopped)."""
        return self.write_count + self.dropped.value + self.held.value

    def share(self, shared: bool = True):
        super().share(shared)
        if shared:
            self._write_lock = OwnedLock(self.lock_timeout)
        return self

    def extend(self, data, *args, **kwargs):
        if isinstance(data, LazyStackedTensorDict):
            data = data.contiguous()
        if self.n_step > 1 and "steps_to_next_obs" not in data.keys():
            # TorchRL lays a shared storage out from a probe of the env, which no postproc sees:
            # a key missing there is dropped from every worker's write, silently.
            data.set("steps_to_next_obs", torch.ones(data.shape, dtype=torch.long))
        if not data.batch_size.numel():  # an n-step window's first, short rollout
            return torch.zeros(0, dtype=torch.long)
        data = data.reshape(-1) if data.ndim > 1 else data
        finite = torch.ones(data.shape, dtype=torch.bool)
        for key in CHECKED_KEYS:
            if key in data.keys(include_nested=True):
                finite &= torch.isfinite(data.get(key)).reshape(data.shape[0], -1).all(-1)
        if not finite.all():
            with self.dropped.get_lock():
                self.dropped.value += int((~finite).sum())
            data = data[finite]
            if not data.batch_size.numel():
                return torch.zeros(0, dtype=torch.long)
        return super().extend(data, *args, **kwargs)


class PrioritizedFrameReplayBuffer(FrameReplayBuffer, TensorDictPrioritizedReplayBuffer):
    """The frame buffer with prioritized sampling, TorchRL's ``sync=False`` layout.

    The workers write as into the uniform buffer (TorchRL gives their copies a uniform sampler);
    the learner owns the sum-tree, and before each sample marks the slots written since the
    last one (from the storage's write count, wrapping around a full buffer) with the largest
    priority seen. Samples carry ``index`` and ``priority_weight``, (pᵢ / min p)^−β; after an
    update ``update_tensordict_priority(batch)`` sets each sampled slot's priority to its
    ``td_error``.
    """

    def state_dict(self) -> dict:
        """TorchRL's, with the learner's sum-tree and the count of frames it has marked: the
        ``sync=False`` layout keeps them outside ``_sampler``, and TorchRL's own drops them."""
        return {**super().state_dict(), "_prioritized_sampler": self.prioritized_sampler.state_dict(),
                "_prioritized_sampler_write_count": self._prioritized_sampler_write_count}

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        self.prioritized_sampler.load_state_dict(state_dict["_prioritized_sampler"])
        self._prioritized_sampler_write_count = state_dict["_prioritized_sampler_write_count"]


class PlainViewMemmapStorage(LazyMemmapStorage):
    """TorchRL's memory-mapped storage, read through plain-tensor views of the same memory.

    Indexing the memory-mapped TensorDict wraps each result in a ``MemoryMappedTensor``, which
    parses its file path, for every key and twice a read (slice to the length, then index);
    the views skip it. A sampler's index (one 1-D tensor) is gathered key by key with
    ``index_select`` into a TensorDict built without TensorDict's checks, faster than TensorDict
    indexing of the views (``docs/results/component-costs-2026-12-13-to-15.md`` has the
    figures). The views are rebuilt when the storage is replaced (its first write) and never
    pickled to the workers.
    """

    _views: tuple[TensorDictBase, TensorDictBase, tuple] | None = None  # (the storage, its views, their tree)

    def get(self, index):
        if not self.initialized:
            return super().get(index)
        if self._views is None or self._views[0] is not self._storage:
            views = self._storage.apply(lambda t: t.as_subclass(torch.Tensor))
            self._views = (self._storage, views, _tree(views))
        length = None if self._is_full else self._len_along_dim0
        if isinstance(index, torch.Tensor) and index.dim() == 1 and self.ndim == 1 and not (
            index.dtype.is_floating_point or index.dtype == torch.bool
        ):
            return _gather(self._views[2], index, length)
        views = self._views[1]
        return (views if length is None else views[:length])[index]

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_views", None)
        return state


def _tree(td: TensorDictBase) -> tuple:
    """(device, batch dims after the first, {key: tensor or subtree}): what ``_gather`` walks."""
    return td.device, td.batch_size[1:], {
        key: _tree(value) if isinstance(value, TensorDictBase) else value for key, value in td.items()
    }


def _gather(tree: tuple, index: torch.Tensor, length: int | None) -> TensorDict:
    """Rows ``index`` of every leaf, among the first ``length`` (an index past them raises, as
    TorchRL's storage does)."""
    device, batch_tail, leaves = tree
    return TensorDict._new_unsafe(
        {
            key: _gather(leaf, index, length) if isinstance(leaf, tuple)
            else (leaf if length is None else leaf[:length]).index_select(0, index)
            for key, leaf in leaves.items()
        },
        batch_size=torch.Size([index.numel(), *batch_tail]),
        device=device,
        nested=False,
    )


def make_replay_buffer(
    capacity: int, batch_size: int, scratch_dir: Path, lock_timeout: float = 5.0, n_step: int = 1,
    priorities: dict | None = None,
) -> FrameReplayBuffer:
    """Replay over ``capacity`` transitions stored on disk in ``scratch_dir``: uniform, or
    prioritized when ``priorities`` gives its ``alpha``, ``beta`` and ``eps``.

    Args:
        capacity: transitions kept; the oldest are overwritten past it.
        batch_size: transitions per ``sample()`` (the learner's batch × ``replay.sample_ahead``).
        scratch_dir: the folder of the memory-mapped storage, emptied first.
        lock_timeout: seconds a write may hold the buffer's lock. A write (an extend of one
            batch) takes milliseconds: a lock held longer means a hung worker.
        n_step: the steps its transitions span (``NStepReturns`` makes them in the workers).
        priorities: ``PrioritizedSampler``'s ``alpha``, ``beta`` and ``eps``; None: uniform.

    The scratch folder is the live storage of this process's run and starts empty; what
    persists is the copy in each checkpoint, which ``restore_buffer`` brings back on resume.
    """
    shutil.rmtree(scratch_dir, ignore_errors=True)
    scratch_dir.mkdir(parents=True)
    storage = PlainViewMemmapStorage(capacity, scratch_dir=str(scratch_dir))
    if priorities is not None:
        return PrioritizedFrameReplayBuffer(
            storage=storage, batch_size=batch_size, shared=True, lock_timeout=lock_timeout, n_step=n_step, sync=False,
            **priorities,
        )
    return FrameReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=batch_size, shared=True,
                             lock_timeout=lock_timeout, n_step=n_step)


class BatchesAhead:
    """The learner's batches, ``batch_size`` rows each, cut from one sample of several.

    Uniform sampling with replacement draws each batch independently of the others, so the
    batches of one sample differ from batches drawn in turn only in missing the frames written
    in the meantime: at UTD 1, as many frames as there are batches in the sample. The buffer's
    own ``batch_size`` sets how many rows one sample gathers: one gather for several batches
    costs a fraction of a gather each (``docs/results/component-costs-2026-12-13-to-15.md``).
    On a GPU ``device``, the sample moves there whole, one copy per key for all its batches
    rather than one per key and batch.
    """

    def __init__(self, replay_buffer: ReplayBuffer, batch_size: int, device: torch.device | None = None):
        self.replay_buffer = replay_buffer
        self.batch_size = batch_size
        self.device = device if device is not None and device.type != "cpu" else None
        self._ahead: list[TensorDictBase] = []

    def __call__(self) -> TensorDictBase:
        if not self._ahead:
            sample = self.replay_buffer.sample()
            if self.device is not None:
                sample = sample.to(self.device, non_blocking=True)
            self._ahead = list(reversed(sample.split(self.batch_size)))
        return self._ahead.pop()


def anneal_beta(replay_buffer: ReplayBuffer, beta: float, progress: float) -> None:
    """The importance weights' exponent, from ``beta`` at the start to 1 at the run's end
    (``progress`` 0 → 1), as Schaul et al. (2016) anneal it; nothing for a uniform buffer."""
    sampler = getattr(replay_buffer, "_prioritized_sampler", None)
    if sampler is not None:
        sampler.beta = beta + (1.0 - beta) * min(1.0, progress)


def written_since(replay_buffer: FrameReplayBuffer, start: int) -> tuple[TensorDictBase | None, int]:
    """The frames written from write count ``start`` on (at most a buffer's worth; None if none),
    and the write count they end at.

    Read under the write lock: a worker's extend counts its frames before the storage's length
    covers them, and reading in between indexed past the end (seen once on HalfCheetah).
    """
    with replay_buffer.write_lock:
        end = replay_buffer.write_count
        if end <= start:
            return None, end
        capacity = replay_buffer.storage.max_size
        return replay_buffer.storage[torch.arange(start, start + min(end - start, capacity)) % capacity], end


def episode_returns(frames) -> list[float]:
    """Returns of the episodes that ended among ``frames``."""
    return frames.get(("next", "episode_reward")).squeeze(-1)[episode_ends(frames)].tolist()
