"""The shared replay buffer: a memory-mapped TensorDict storage under the run folder.

Workers extend it themselves (each one opens the same files); the learner samples it.
"""

from __future__ import annotations

import shutil

import torch
from pathlib import Path

from torchrl.data import LazyMemmapStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

class FrameReplayBuffer(ReplayBuffer):
    """Stores single frames: a worker with batched envs hands its rollout over as [envs, time]."""

    def extend(self, data, *args, **kwargs):
        return super().extend(data.reshape(-1) if data.ndim > 1 else data, *args, **kwargs)


def make_replay_buffer(capacity: int, batch_size: int, scratch_dir: Path) -> ReplayBuffer:
    """Uniform replay over ``capacity`` transitions stored on disk in ``scratch_dir``.

    The scratch folder is the live storage of this process's run and starts empty; what
    persists is the copy in each checkpoint, which ``loads`` brings back on resume.
    """
    shutil.rmtree(scratch_dir, ignore_errors=True)
    scratch_dir.mkdir(parents=True)
    return FrameReplayBuffer(
        storage=LazyMemmapStorage(capacity, scratch_dir=str(scratch_dir)),
        sampler=RandomSampler(),
        batch_size=batch_size,
        shared=True,
    )


def episode_returns(replay_buffer: ReplayBuffer, start: int, count: int) -> list[float]:
    """Returns of the episodes that ended among the ``count`` frames written from ``start`` on."""
    if count <= 0:
        return []
    capacity = replay_buffer.storage.max_size
    index = torch.arange(start, start + min(count, capacity)) % capacity
    frames = replay_buffer.storage[index]
    done = frames.get(("next", "done")).squeeze(-1)
    return frames.get(("next", "episode_reward")).squeeze(-1)[done].tolist()
