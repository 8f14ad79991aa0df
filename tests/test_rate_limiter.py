"""The rate limiter: the learner's admitted updates and the workers' insert gate."""

from __future__ import annotations

import multiprocessing as mp
import time

from collectors.rate_limiter import InsertGate, SamplesPerInsert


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
