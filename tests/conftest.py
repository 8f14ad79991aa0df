"""Every test leaves ``/dev/shm`` as it found it."""

from __future__ import annotations

import gc
import time

import pytest

from helpers import leaked_shm, shm_entries


@pytest.fixture(autouse=True)
def no_leaked_shared_memory():
    """A named semaphore or shared-memory file that the test's processes made and none maps once
    it is over is a leak: it stays until the machine reboots. Their resource tracker unlinks a
    killed process's own entries, a moment after the kill; one this process keeps for its life
    (tqdm's lock) it maps."""
    before = shm_entries()
    yield
    if not leaked_shm(before):
        return  # a full collection costs about 0.3 s with torch loaded: only when something is left
    gc.collect()  # a semaphore of a collected object is unlinked by its finalizer
    deadline = time.monotonic() + 3
    while (leaked := leaked_shm(before)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not leaked, f"left in /dev/shm: {sorted(leaked)}"
