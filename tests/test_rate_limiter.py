"""The rate limiter: the learner's admitted updates and the workers' insert gate."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time

from collectors.rate_limiter import InsertGate, SamplesPerInsert, claimed_frames


def test_updates_follow_the_ratio_after_min_frames():
    limiter = SamplesPerInsert(ratio=0.5, min_frames=1000)
    assert limiter.updates_due(frames=800, updates=0) == 0
    assert limiter.updates_due(frames=1400, updates=0) == 200
    assert limiter.updates_due(frames=1400, updates=150) == 50
    assert limiter.updates_due(frames=1400, updates=300) == 0, "never negative: the learner waits"
    assert limiter.measured(frames=1400, updates=200) == 0.5


def test_insert_limit_is_capped_by_total_frames():
    limiter = SamplesPerInsert(ratio=1.0, min_frames=1000)
    assert limiter.insert_limit(updates=0, tolerance=400, total_frames=10_000) == 1400
    assert limiter.insert_limit(updates=500, tolerance=400, total_frames=10_000) == 1900
    assert limiter.insert_limit(updates=9000, tolerance=400, total_frames=10_000) == 10_000


def _claim(gate: InsertGate, done):
    gate()
    done.set()


def test_gate_blocks_a_worker_without_credit_until_the_limit_rises(tmp_path):
    gate = InsertGate(tmp_path / "gate", frames_per_batch=100, limit=200)
    gate()
    gate()
    assert gate.claimed == 200
    ctx = mp.get_context("spawn")
    done = ctx.Event()
    worker = ctx.Process(target=_claim, args=(gate, done))
    worker.start()
    try:
        assert not done.wait(3), "a worker past the limit must wait"
        gate.set_limit(300)
        assert done.wait(10), "a raised limit must release it"
        assert gate.claimed == 300
    finally:
        worker.join(10)


def test_closed_gate_releases_waiting_workers(tmp_path):
    gate = InsertGate(tmp_path / "gate", frames_per_batch=100, limit=0)
    start = time.monotonic()
    gate.close()
    gate()
    assert time.monotonic() - start < 2
    assert gate.claimed == 0, "a closed gate grants nothing"


def _stop_holding_the_lock(gate: InsertGate, held):
    with gate.locked():
        held.set()
        os.kill(os.getpid(), signal.SIGSTOP)


def test_a_holder_stopped_inside_a_claim_is_named_once_it_has_held_the_lock_too_long(tmp_path):
    """A worker SIGSTOPped inside a claim holds the gate's lock for ever and every other claim
    waits on it: the learner, which never takes the lock, reads who holds it and since when."""
    gate = InsertGate(tmp_path / "gate", frames_per_batch=100, limit=1000)
    assert gate.held_too_long(0) == 0
    ctx = mp.get_context("spawn")
    held = ctx.Event()
    holder = ctx.Process(target=_stop_holding_the_lock, args=(gate, held))
    holder.start()
    try:
        assert held.wait(30)
        assert gate.held_too_long(30) == 0, "held for less than the timeout: not hung"
        time.sleep(1.2)
        assert gate.held_too_long(1) == holder.pid
    finally:
        holder.kill()
        holder.join(10)
    assert gate.held_too_long(1) == holder.pid, "dead, it still holds the lock in the state"
    gate.rebase(0)  # what a restart does once the old workers are gone
    assert gate.held_too_long(0) == 0
    gate()  # the kernel released the dead holder's lock
    assert gate.claimed == 100 and gate.held_too_long(0) == 0
    assert claimed_frames(tmp_path / "gate") == 100
