"""Crash-consistent checkpoints: written into a temporary folder, marked complete, then renamed.

A kill at any moment leaves the previous complete checkpoint intact (TorchRL's ``rb.dumps``
writes in place, so it only ever writes into the temporary folder). The last ``keep`` are kept.
"""

from __future__ import annotations

import logging
import os
import random
import shutil
from pathlib import Path

import numpy as np
import torch
from torchrl.data import ReplayBuffer

MARKER = "COMPLETE"
log = logging.getLogger(__name__)


def rng_state() -> dict:
    """Every generator a run draws from; on a GPU the learner's noise comes from CUDA's (read
    only once CUDA is in use: a CPU run on a GPU machine starts no CUDA context for it)."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")  # absent when saved without CUDA
    if cuda is not None and torch.cuda.is_initialized() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


class Checkpointer:
    """Saves ``state.pt`` (learner, counters, RNG) and the replay buffer under ``root/step-N``."""

    def __init__(self, root: Path, keep: int = 2):
        self.root = root
        self.keep = keep

    def save(self, frames: int, state: dict, replay_buffer: ReplayBuffer) -> Path:
        self.root.mkdir(parents=True, exist_ok=True)
        final = self.root / f"step-{frames:012d}"
        tmp = self.root / f".tmp-{final.name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        torch.save({**state, "rng": rng_state()}, tmp / "state.pt")
        if len(replay_buffer):  # an empty storage is not initialized yet: TorchRL cannot dump it
            replay_buffer.dumps(tmp / "buffer")
        (tmp / MARKER).write_text(str(frames))
        _fsync_dir(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        _fsync_dir(self.root)
        self._prune()
        return final

    def complete(self) -> list[Path]:
        if not self.root.exists():
            return []
        return sorted(p for p in self.root.glob("step-*") if (p / MARKER).exists())

    def latest(self) -> Path | None:
        done = self.complete()
        return done[-1] if done else None

    def load_latest(self) -> tuple[Path, dict]:
        """The newest complete checkpoint whose state loads, and that state. One that does not
        load (a disk error, a file cut short by hand) is skipped for the one before, with a
        warning: a run resumes or evaluates from what is intact."""
        for path in reversed(self.complete()):
            try:
                return path, load_state(path)
            except Exception as err:  # torch.load fails in many ways on a damaged file
                log.warning("checkpoint %s does not load (%s: %s); taking the one before", path, type(err).__name__, err)
        raise FileNotFoundError(f"no complete checkpoint that loads under {self.root}")

    def _prune(self) -> None:
        for old in self.complete()[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        for stale in self.root.glob(".tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)


def load_state(path: Path) -> dict:
    """On the CPU whatever device saved it: a checkpoint from a GPU run loads on a machine
    without one, and ``load_state_dict`` copies it onto the learner's device."""
    return torch.load(path / "state.pt", map_location="cpu", weights_only=False)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
