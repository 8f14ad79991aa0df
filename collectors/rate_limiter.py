"""Reverb-style rate limiting between the collectors and the learner.

The learner keeps ``updates ≈ ratio × (frames − min_frames)``; the workers may insert at most
``tolerance`` frames beyond what that ratio has consumed. TorchRL's multiprocess collectors do
not bound this themselves: with a replay buffer, a worker whose queue slot is taken collects and
inserts again every queue timeout while the learner is busy (the buffer then holds several
times the frames handed to the loop), so the workers' side is gated here, from a pre-collect
hook.
"""

from __future__ import annotations

import fcntl
import math
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class SamplesPerInsert:
    """The learner's side: how many updates the inserted frames admit."""

    ratio: float
    min_frames: int

    def updates_due(self, frames: int, updates: int) -> int:
        if frames < self.min_frames:
            return 0
        return max(0, math.floor(self.ratio * (frames - self.min_frames)) - updates)

    def insert_limit(self, updates: int, tolerance: int, total_frames: int) -> int:
        """Frames the workers may have inserted: those ``updates`` stand for, plus ``tolerance``,
        never past ``total_frames``."""
        return min(self.min_frames + math.ceil(updates / self.ratio) + tolerance, total_frames)

    def measured(self, frames: int, updates: int) -> float:
        return updates / max(1, frames - self.min_frames)


def claimed_frames(path: Path) -> int:
    """The frames claimed so far at the gate whose state file is ``path`` (0 while it does not
    exist yet): what a process watching a run from outside reads of its progress."""
    path = Path(path)
    return InsertGate.read_claimed(path) if path.exists() else 0


class InsertGate:
    """The workers' side: each batch claims its frames first and waits while none are left.

    The state, [limit, claimed, the claim lock's holder, since when it holds it], lives in a small
    memory-mapped file so that the gate survives any pickling into spawned workers; claims take
    an ``flock``. Installed as the TorchRL collector's ``pre_collect_hook``. ``close()`` releases
    every waiting worker for shutdown.

    Args:
        path: the state file, created (or overwritten) here.
        frames_per_batch: the frames each claim takes, one worker's batch.
        limit: the frames the workers may claim in all, moved by the learner (``set_limit``).
        claimed: the frames claimed already (a resumed run's).
    """

    #: A waiting worker looks again after 1 ms, then ever less often, up to every 20 ms: at UTD 1
    #: the workers wait most of the time, and each look takes a learner core for a moment.
    FIRST_PAUSE_S, MAX_PAUSE_S = 0.001, 0.02

    def __init__(self, path: Path, frames_per_batch: int, limit: int, claimed: int = 0):
        self.path = Path(path)
        self.frames_per_batch = frames_per_batch
        np.array([limit, claimed, 0, 0], dtype=np.int64).tofile(self.path)
        self._state = None

    def __getstate__(self) -> dict:
        return {"path": self.path, "frames_per_batch": self.frames_per_batch, "_state": None}

    @property
    def state(self) -> np.memmap:
        if self._state is None:
            self._state = np.memmap(self.path, dtype=np.int64, mode="r+", shape=(4,))
        return self._state

    def held_too_long(self, timeout: float) -> int:
        """The pid that has held the claim lock for over ``timeout`` s, 0 if none: a worker
        stopped inside a claim (SIGSTOP) holds it for ever, and every other worker's next claim
        waits on it, so the learner, which never takes it, watches it instead."""
        holder, since = int(self.state[2]), int(self.state[3])
        return holder if holder and time.monotonic_ns() - since > timeout * 1e9 else 0

    @contextmanager
    def locked(self):
        """The claim lock, with its holder's pid and the time it took the lock in the state."""
        with open(self.path, "rb") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            self.state[3], self.state[2] = time.monotonic_ns(), os.getpid()
            try:
                yield
            finally:
                self.state[2] = 0
                fcntl.flock(lock, fcntl.LOCK_UN)

    def __call__(self) -> None:
        pause = self.FIRST_PAUSE_S
        while True:
            if self.state[0] < 0:  # closing: let the worker reach the stop message first
                time.sleep(0.5)
                return
            if self.try_claim():
                return
            time.sleep(pause)
            pause = min(2 * pause, self.MAX_PAUSE_S)

    def try_claim(self) -> bool:
        """Claim one batch if the limit allows it, without waiting (the Ray backend's learner
        claims for its actors before asking them for a batch)."""
        state = self.state
        if state[1] + self.frames_per_batch > state[0]:  # an unlocked look: waiting workers poll without the lock
            return False
        with self.locked():
            if state[1] + self.frames_per_batch <= state[0]:
                state[1] += self.frames_per_batch
                return True
            return False

    def set_limit(self, limit: int) -> None:
        self.state[0] = limit

    def rebase(self, inserted: int) -> None:
        """Forget the claims of workers that are gone, and the lock one of them may have died
        holding: fresh workers start from what is in."""
        self.state[1], self.state[2] = inserted, 0

    def close(self) -> None:
        """Release the waiting workers for shutdown. A batch a worker then collects is dropped by
        TorchRL, since the stop message is already in its pipe: nothing lands past the stop."""
        self.state[0] = -1

    @property
    def claimed(self) -> int:
        return int(self.state[1])

    @staticmethod
    def read_claimed(path: Path) -> int:
        state = np.fromfile(path, dtype=np.int64)
        return int(state[1]) if state.size in (2, 4) else 0  # 2 values: a gate file kept without its lock's holder


class RateLimiter:
    """Both sides of the rate limit over one shared buffer, and the run's frame count.

    The learner asks how many updates are due and, after them, ``release``s the gate to what
    they consumed plus ``tolerance`` (two batches per worker), never past ``total_frames``
    rounded up to whole batches (workers claim whole batches: a cap between two would admit
    none at the end). ``frames`` are those the workers collected in this run, read off the
    buffer: those it holds, dropped or held back included.

    Args:
        replay_buffer: the shared buffer (``frames_seen``: every frame the workers handed over).
        gate_path: the file of the workers' ``InsertGate``.
        ratio: updates per collected frame (``utd_ratio``).
        min_frames: frames before the first update.
        total_frames: the run's end.
        workers: how many workers claim from the gate.
        frames_per_batch: one worker's batch, one claim.
        frames: frames of the run before this session (a resumed run's).
        updates: updates of the run before this session.
    """

    def __init__(self, replay_buffer, gate_path: Path, *, ratio: float, min_frames: int, total_frames: int,
                 workers: int, frames_per_batch: int, frames: int = 0, updates: int = 0):
        self.replay_buffer = replay_buffer
        self.samples = SamplesPerInsert(ratio, min_frames)
        self.total_frames, self.workers, self.frames_per_batch = total_frames, workers, frames_per_batch
        self.tolerance = 2 * workers * frames_per_batch
        self.frame_cap = math.ceil(total_frames / frames_per_batch) * frames_per_batch
        self._before = replay_buffer.frames_seen - frames
        limit = self.samples.insert_limit(updates, self.tolerance, self.frame_cap)
        self.gate = InsertGate(gate_path, frames_per_batch, limit=limit, claimed=frames)

    @property
    def frames(self) -> int:
        return self.replay_buffer.frames_seen - self._before

    def all_in(self) -> bool:
        """Every frame of the run is in the buffer, some perhaps not yet yielded by a collector."""
        return self.frames >= self.total_frames

    def updates_due(self, frames: int, updates: int) -> int:
        return self.samples.updates_due(frames, updates)

    def measured(self, frames: int, updates: int) -> float:
        return self.samples.measured(frames, updates)

    def release(self, updates: int) -> None:
        """Raise the gate to what ``updates`` consumed plus the tolerance. A worker has at most
        one batch claimed and not yet inserted; claims beyond that were dropped (TorchRL skips a
        rollout when a message arrives mid-collection) and are handed back, so the gate never
        deadlocks."""
        lost = max(0, self.gate.claimed - self.frames - self.workers * self.frames_per_batch)
        self.gate.set_limit(self.samples.insert_limit(updates, self.tolerance, self.frame_cap) + lost)

    def restart(self) -> None:
        """For fresh workers, once the old ones are gone: the gate forgets their claims. Frames a
        dead worker inserted without telling the loop are counted only at the next batch, so the
        gate lets one batch per worker through whatever the ratio: otherwise none could arrive."""
        frames = self.frames
        self.gate.rebase(frames)
        self.gate.set_limit(min(frames + self.workers * self.frames_per_batch, self.frame_cap))

    def close(self) -> None:
        """Release every waiting worker, to stop."""
        self.gate.close()
