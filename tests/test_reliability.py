"""Faults on a fixed schedule: a worker that raises or is killed, signals, a kill mid-checkpoint,
NaN from an env, bad actions, a lock left by a dead worker. Each run has a hard timeout."""

from __future__ import annotations

import importlib.util
import json
import multiprocessing
import os
import random
import re
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import psutil
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from collectors.guard import ActionError, EnvGuard, NonFiniteError, VectorEnvGuard
from helpers import (children, command_line, finish, launch, leaked_shm, run, shm_entries, stderr_of, summary_of,
                     wait_for_claims, workers_of)
from collectors.replay import OwnedLock, WriteLockLost, make_replay_buffer
from collectors.warm import worker_pids
from pipeline.checkpoint import Checkpointer, load_state, restore_buffer, verified

#: Faults, not learning, are under test: a quarter of the updates, weights pushed every 25.
LIGHT = ["utd_ratio=0.25", "publish_every=25"]
SHORT = ["total_frames=1600", "eval_every=100000", *LIGHT]


def buffer_sizes(run_dir: Path) -> list[float]:
    acc = EventAccumulator(str(run_dir / "tb")).Reload()
    return [e.value for e in acc.Scalars("train/buffer_size")]


@pytest.mark.slow  # the restart path is also in the SIGKILLed-worker test
def test_env_raising_in_one_worker_is_restarted_and_the_run_finishes(tmp_path, monkeypatch):
    monkeypatch.setenv("FAULT_STEP", "300")
    monkeypatch.setenv("FAULT_ONCE", str(tmp_path / "fault-fired"))
    summary = run(tmp_path, "env=fault_envs:RaisingPendulum-v0", *SHORT)
    assert summary["exit_code"] == 0 and summary["frames"] == 1600 == summary["buffer_size"]
    assert summary["worker_restarts"] == 1
    [failure] = summary["worker_failures"]
    assert (failure["type"], failure["message"]) == ("RuntimeError", "scheduled fault at step 300")
    sizes = buffer_sizes(tmp_path / "run")
    assert sizes == sorted(sizes) and len(sizes) >= 2, sizes
    assert not children()


@pytest.mark.slow  # the default suite's 10 minutes; the restart path itself is in the tests above
def test_repeated_failures_stop_after_max_worker_restarts_with_a_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setenv("FAULT_STEP", "250")  # every env instance, every time: restarts cannot help
    summary = run(tmp_path, "env=fault_envs:RaisingPendulum-v0", "collector.max_worker_restarts=1", *SHORT)
    assert summary["exit_code"] == 1
    assert summary["worker_restarts"] == 1 and len(summary["worker_failures"]) == 2
    assert "max_worker_restarts" in summary["error"] and "RuntimeError" in summary["error"]
    assert Checkpointer(tmp_path / "run" / "checkpoints").latest() is not None
    assert not children()


@pytest.mark.parametrize(
    "env_id, key, envs",
    [("NaNRewardPendulum-v0", "reward", 1),
     # one env's guard is also checked alone (test_guard_on_a_non_finite_step); 2 envs run the vector guard
     pytest.param("NaNObsPendulum-v0", "observation", 1, marks=pytest.mark.slow), ("NaNObsPendulum-v0", "observation", 2)],
)
def test_non_finite_env_output_stops_the_run_naming_key_worker_and_step(tmp_path, monkeypatch, env_id, key, envs):
    monkeypatch.setenv("FAULT_STEP", "150")
    summary = run(tmp_path, f"env=fault_envs:{env_id}", f"collector.envs_per_worker={envs}", *SHORT)
    assert summary["exit_code"] == 1 and summary["worker_restarts"] == 0
    error = summary["error"]
    assert f"NonFiniteError: non-finite {key}" in error and "step 150" in error and "worker " in error, error
    assert not children()


def test_non_finite_drop_mode_drops_and_counts_and_the_buffer_stays_finite(tmp_path, monkeypatch):
    monkeypatch.setenv("FAULT_STEP", "50")
    summary = run(tmp_path, "env=fault_envs:NaNObsPendulum-v0", "collector.non_finite=drop", *SHORT)
    assert summary["exit_code"] == 0 and summary["worker_restarts"] == 0
    assert summary["dropped_non_finite"] >= 1600 // 50 - 2 * 2, summary  # all but those in flight at the stop
    rb = make_replay_buffer(1_000_000, 256, tmp_path / "scan")  # the run's capacity
    restore_buffer(verified(Path(summary["checkpoint"])), rb)
    data = rb.storage[: len(rb)]
    assert len(rb) == summary["buffer_size"] > 0
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert torch.isfinite(data.get(key)).all(), key


def _guarded(**kwargs) -> EnvGuard:
    env = EnvGuard(gym.make("Pendulum-v1"), worker=1, index=0, **kwargs)
    env.reset(seed=0)
    return env


@pytest.mark.parametrize(
    "action, words",
    [(np.zeros(2, np.float32), "shape (2,)"), (np.array([np.nan], np.float32), "non-finite action"),
     (np.array([2.5], np.float32), "outside the bounds")],
)
def test_bad_action_is_rejected_before_env_step(action, words, tmp_path):
    env = _guarded(fault_dir=tmp_path)
    before = env.unwrapped.state.copy()
    with pytest.raises(ActionError, match=re.escape(words)) as err:
        env.step(action)
    assert "worker 1" in str(err.value)
    assert (env.unwrapped.state == before).all(), "the env must not have been stepped"
    [report] = [json.loads(p.read_text()) for p in tmp_path.glob("worker-1-*.json")]
    assert report["type"] == "ActionError" and words in report["message"]


def test_float32_rounding_at_the_bound_is_not_out_of_bounds():
    env = _guarded()
    env.step(np.array([np.float32(2.0) + np.float32(1e-6)], np.float32))


@pytest.mark.parametrize("mode", ["stop", "drop"])
def test_guard_on_a_non_finite_step(mode):
    env = _guarded(non_finite=mode)
    env.unwrapped.state = np.array([np.nan, 0.0])
    if mode == "stop":
        with pytest.raises(NonFiniteError, match=r"non-finite observation .* worker 1, env 0, step 1"):
            env.step(np.zeros(1, np.float32))
    else:
        *_, truncated, _ = env.step(np.zeros(1, np.float32))
        assert truncated, "drop mode ends the episode so that the next frame starts afresh"


def _guarded_vector(n: int = 3, **kwargs) -> VectorEnvGuard:
    guards = [partial(EnvGuard, gym.make("Pendulum-v1"), 1, index, **kwargs) for index in range(n)]
    env = VectorEnvGuard(gym.vector.SyncVectorEnv(guards, autoreset_mode=gym.vector.AutoresetMode.DISABLED))
    env.reset(seed=0)
    return env


@pytest.mark.parametrize(
    "row, words",
    [(None, "actions of shape (3, 2) from worker 1"), (np.nan, "non-finite action"), (2.5, "outside the bounds")],
)
def test_a_vector_guard_rejects_the_batch_naming_the_env(row, words, tmp_path):
    env = _guarded_vector(fault_dir=tmp_path)
    before = [guard.unwrapped.state.copy() for guard in env.guards]
    actions = np.zeros((3, 2) if row is None else (3, 1), np.float32)
    if row is not None:
        actions[2] = row
    with pytest.raises(ActionError, match=re.escape(words)) as err:
        env.step(actions)
    assert row is None or "worker 1, env 2, step 0" in str(err.value)
    assert all((guard.unwrapped.state == state).all() for guard, state in zip(env.guards, before)), "no env stepped"
    [report] = [json.loads(p.read_text()) for p in tmp_path.glob("worker-1-*.json")]
    assert report["type"] == "ActionError" and words in report["message"]


@pytest.mark.parametrize("mode", ["stop", "drop"])
def test_a_vector_guard_on_a_non_finite_step_acts_on_that_env_only(mode):
    env = _guarded_vector(non_finite=mode)
    env.guards[1].unwrapped.state = np.array([np.nan, 0.0])
    if mode == "stop":
        with pytest.raises(NonFiniteError, match=r"non-finite observation .* worker 1, env 1, step 1"):
            env.step(np.zeros((3, 1), np.float32))
    else:
        *_, truncated, _ = env.step(np.zeros((3, 1), np.float32))
        assert truncated.tolist() == [False, True, False]


def _hold_and_die(lock: OwnedLock) -> None:
    lock.__enter__()
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_lock_left_by_a_killed_process_raises_instead_of_hanging():
    """TorchRL's shared buffer takes a plain lock in extend and sample: a worker killed
    mid-extend would hang the learner's next sample forever."""
    lock = OwnedLock(timeout=30)  # the holder is known dead long before
    holder = multiprocessing.get_context("spawn").Process(target=_hold_and_die, args=(lock,))
    holder.start()
    holder.join(30)
    start = time.monotonic()
    with pytest.raises(WriteLockLost, match=str(holder.pid)):
        with lock:
            pass
    assert time.monotonic() - start < 2


def _wait_and_hold(lock: OwnedLock, ready, seconds: float) -> None:
    ready.set()
    with lock:
        time.sleep(seconds)


def test_a_wait_behind_a_long_checkpoint_counts_the_holders_time_only():
    """The learner holds the lock through a checkpoint, for longer than the timeout, while two
    workers wait to write; the one that writes second waited longer than the timeout, but
    behind a checkpoint and a write of less than the timeout each: no hang."""
    context = multiprocessing.get_context("fork")  # the target needs nothing of torch's
    lock = OwnedLock(timeout=1.0)
    ready = [context.Event() for _ in range(2)]
    writers = [context.Process(target=_wait_and_hold, args=(lock, r, 0.6)) for r in ready]
    with lock:  # the learner's checkpoint
        for writer in writers:
            writer.start()
        assert all(r.wait(60) for r in ready)
        time.sleep(1.5)
    for writer in writers:
        writer.join(30)
    assert [w.exitcode for w in writers] == [0, 0]


class _CleanUpFailed:
    """A collector whose iterator fails as TorchRL 0.14.1's does when a worker died beside a
    SIGSTOPped one: its clean-up SIGTERMs the stopped worker, then cannot close it."""

    def __init__(self, procs):
        self.procs, self.num_workers = procs, len(procs)

    def __iter__(self):
        yield from ()  # a generator, as TorchRL's: the error comes at the first next()
        raise ValueError("Cannot close a process while it is still running. You should first call join() or terminate().")


def test_a_worker_that_died_waiting_on_a_stopped_writer_names_the_writer(tmp_path):
    """Worker 0, SIGSTOPped mid-write, holds the buffer's write lock; worker 1's extend gives up
    after collector.timeout_s and exits. The failure names worker 0, not TorchRL's ValueError
    on closing worker 1, and the restart then kills worker 0."""
    from collectors.processes import ProcessWorkers
    from collectors.supervisor import WorkerFailure

    context = multiprocessing.get_context("spawn")
    writer, waiter = context.Process(target=time.sleep, args=(60,)), context.Process(target=sys.exit, args=(1,))
    for proc in (writer, waiter):
        proc.start()
    waiter.join(30)
    lock = OwnedLock(timeout=5)
    lock._owner.value, lock._since.value = writer.pid, time.monotonic() - 6  # as the stopped writer left it
    try:
        workers = ProcessWorkers(_CleanUpFailed([writer, waiter]), tmp_path, batch_timeout=10, write_lock=lock)
        with pytest.raises(WorkerFailure) as failure:
            next(iter(workers.batches()))
        assert failure.value.worker == 0, failure.value
        assert failure.value.reason.startswith(f"held the replay buffer's write lock for over 5 s (pid {writer.pid}: ")
    finally:
        writer.kill()
        writer.join(10)


def test_a_worker_stopped_inside_a_claim_is_named_and_the_run_finishes(tmp_path, monkeypatch):
    """A worker SIGSTOPped while it held the insert gate's lock: its peer's next claim waits on
    it, so no batch comes. The learner reported only that after the batch timeout (60 s), naming
    no worker. It now names the stopped one once it has held the lock for collector.timeout_s, and
    the restarted run finishes with every frame."""
    once = tmp_path / "once"
    monkeypatch.setenv("FAULT_STEP", "150")
    monkeypatch.setenv("FAULT_ONCE", str(once))
    monkeypatch.setenv("FAULT_GATE", str(tmp_path / "run" / "insert_gate"))
    summary = run(tmp_path, "env=fault_envs:GateStopPendulum-v0", *SHORT, "collector.workers=2",
                  "collector.envs_per_worker=1", "collector.timeout_s=5")
    assert summary["frames"] >= 1600 and summary["worker_restarts"] == 1, summary
    failure = summary["worker_failures"][0]
    assert "held the insert gate's lock for over 5 s" in failure["reason"] and failure["worker"] in (0, 1), failure
    stopped_at = float(once.read_text().split()[0])
    assert stopped_at + 5 < failure["detected_at"] < stopped_at + 5 + 20, failure


def test_a_worker_stopped_mid_write_is_named_and_the_run_finishes(tmp_path, monkeypatch):
    """A worker SIGSTOPped while it held the replay buffer's write lock, in a real run: its peer's
    next extend gives up after collector.timeout_s and exits, and TorchRL's clean-up kills the
    stopped one: the failure names the stopped one as the lock's holder (not the peer's exit, nor
    the clean-up's SIGKILL), and the restarted run finishes with every frame."""
    once = tmp_path / "once"
    monkeypatch.setenv("FAULT_STEP", "150")
    monkeypatch.setenv("FAULT_ONCE", str(once))
    summary = run(tmp_path, "env=fault_envs:WriteStopPendulum-v0", *SHORT, "collector.workers=2",
                  "collector.envs_per_worker=1", "collector.timeout_s=5")
    assert summary["frames"] >= 1600 and summary["worker_restarts"] == 1, summary
    (failure,) = summary["worker_failures"]
    stopped_at, pid = once.read_text().split()
    assert failure["reason"].startswith(f"held the replay buffer's write lock for over 5 s (pid {pid}: "), failure
    assert failure["worker"] in (0, 1) and float(stopped_at) + 5 < failure["detected_at"] < float(stopped_at) + 5 + 20, failure


def kill_one_worker_and_finish(tmp_path: Path, kill_at: int, sig=signal.SIGKILL, total: int = 2000, within: float = 5,
                               extra: tuple[str, ...] = ()) -> dict:
    """Train in a subprocess, ``sig`` one of its 2 workers once ``kill_at`` frames are claimed."""
    run_dir, shm = tmp_path / "run", shm_entries()
    proc = launch(run_dir, f"total_frames={total}", "eval_every=100000", *LIGHT, *extra)
    try:
        wait_for_claims(run_dir, kill_at, proc)
        victim = random.choice(workers_of(proc))
        killed_at = time.time()
        victim.send_signal(sig)
        finish(proc, 240)
        summary = summary_of(run_dir)
        summary["finished_s"] = time.time() - killed_at
        assert summary["frames"] == total == summary["buffer_size"], summary
        assert summary["worker_restarts"] == 1, summary
        summary["detection_s"] = summary["worker_failures"][0]["detected_at"] - killed_at
        assert summary["detection_s"] < within, summary
        sizes = buffer_sizes(run_dir)
        assert sizes == sorted(sizes), sizes
        assert not psutil.pid_exists(victim.pid) or victim.status() == psutil.STATUS_ZOMBIE
        assert not leaked_shm(shm), leaked_shm(shm)
        return summary
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def test_sigkilled_worker_is_detected_restarted_and_the_run_finishes(tmp_path):
    summary = kill_one_worker_and_finish(tmp_path, kill_at=1000)
    assert "SIGKILL" in summary["worker_failures"][0]["reason"]


@pytest.mark.parametrize("fault, reason, timeout", [("kill", "failed to start", 60),
                                                    pytest.param("stop", "did not start within 10 s", 10, marks=pytest.mark.slow)])
def test_a_worker_killed_or_stopped_while_starting_is_restarted(tmp_path, monkeypatch, fault, reason, timeout):
    """TorchRL waits for every worker's start-up message: one SIGKILLed raised deep inside it,
    and one SIGSTOPped hung the learner for ever (Ctrl-C included). A killed worker is found at
    once; its restart gets the default timeout, which a machine busy with other work needs."""
    monkeypatch.setenv("FAULT_INIT", fault)
    monkeypatch.setenv("FAULT_ONCE", str(tmp_path / "once"))
    summary = run(tmp_path, "env=fault_envs:StartupFaultPendulum-v0", *SHORT, f"collector.batch_timeout_s={timeout}")
    assert summary["exit_code"] == 0 and summary["frames"] == 1600, summary
    assert summary["worker_restarts"] == 1 and reason in summary["worker_failures"][0]["reason"], summary
    assert not children()


@pytest.mark.slow
def test_a_sync_run_with_a_killed_worker_finishes_with_every_frame_and_update(tmp_path):
    """Sync workers deliver in rounds: after a restart, the last round must not wait on a worker
    the gate no longer admits once all frames are in the buffer (an exit 1, or the batch timeout)."""
    summary = kill_one_worker_and_finish(tmp_path, kill_at=1600, total=4000, extra=("collector.sync=true", "collector.batch_timeout_s=90"))
    assert summary["exit_code"] == 0 and summary["updates"] == (4000 - 400) // 4, summary  # UTD 0.25 past 400
    assert summary["finished_s"] < 90, summary


def test_hung_worker_never_blocks_the_learner(tmp_path):
    """A SIGSTOPped worker answers nothing: the weight push gives up after collector.timeout_s
    (or, stopped holding a lock the other worker waits on, it is named once it has held it that long).

    Alone this is detected a little after the 5 s timeout; on a machine busy with other work the
    learner reaches its next push later. The bound is what matters: a few timeouts, never the
    batch timeout (60 s) or a hang.
    """
    summary = kill_one_worker_and_finish(tmp_path, kill_at=800, sig=signal.SIGSTOP, within=5 + 20, total=1600)
    reason = summary["worker_failures"][0]["reason"]
    stopped_in_a_lock = any(said in reason for said in ("blocked the replay buffer", "held the insert gate's lock for over 5 s",
                                                        "held the replay buffer's write lock for over 5 s"))
    assert "did not acknowledge a weight push within 5 s" in reason or stopped_in_a_lock, reason


@pytest.mark.slow
@pytest.mark.parametrize("trial", range(10))
def test_sigkill_of_a_worker_at_random_times(tmp_path, trial):
    random.seed(trial)
    kill_at = random.randrange(300, 1800)
    summary = kill_one_worker_and_finish(tmp_path, kill_at=kill_at)
    print(f"trial {trial}: SIGKILL at {kill_at} claimed frames, detected in {summary['detection_s']:.2f} s")


@pytest.mark.slow  # a damaged checkpoint's resume is also in test_run_folder.py
def test_sigkill_mid_checkpoint_leaves_a_checkpoint_that_resumes(tmp_path):
    """The learner SIGKILLed while the next checkpoint is half written: its workers die with it;
    resume loads the previous checkpoint, logs the frames lost, and the run goes on with
    counters, buffer and learner state in step."""
    run_dir = tmp_path / "run"
    checkpoints = run_dir / "checkpoints"
    proc = launch(run_dir, "total_frames=100000", "checkpoint_every=600", "eval_every=100000", *LIGHT)
    try:
        wait_for_claims(run_dir, 800, proc)
        deadline = time.monotonic() + 120
        while not Checkpointer(checkpoints).complete() and time.monotonic() < deadline:
            time.sleep(0.01)
        while not any(checkpoints.glob(".tmp-*")) and time.monotonic() < deadline:
            time.sleep(0.002)
        complete_before = Checkpointer(checkpoints).complete()
        # the workers, the fork server and the resource tracker: none outlives the learner
        descendants = psutil.Process(proc.pid).children(recursive=True)
        assert len(workers_of(proc)) >= 2 and any("forkserver" in command_line(p) for p in descendants)
        proc.kill()  # the main process only
        assert any(checkpoints.glob(".tmp-*")) and complete_before, "no checkpoint write to interrupt"
        proc.wait(10)
        gone, alive = psutil.wait_procs(descendants, timeout=5)
        assert not alive, [command_line(p) for p in alive]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    latest = Checkpointer(checkpoints).latest()
    state = load_state(latest)
    frames = state["progress"]["frames"]
    assert state["learner"]["updates"] == state["progress"]["updates"] > 0
    resumed = launch(run_dir, f"resume={run_dir}", f"total_frames={frames + 400}")
    stderr = finish(resumed, 240)
    summary = summary_of(run_dir)
    assert summary["frames"] == frames + 400 == summary["buffer_size"]
    assert summary["frames_lost_on_resume"] > 0 and "are lost" in stderr, (summary, stderr[-2000:])
    assert not any(checkpoints.glob(".tmp-*")), "the half-written checkpoint is cleaned up"


NEEDS_RAY = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="the .[ray] extra is not installed")


@pytest.mark.parametrize(
    "sig, group, code, backend",
    [(signal.SIGTERM, False, 143, "process"), (signal.SIGINT, True, 130, "process"),
     pytest.param(signal.SIGINT, False, 130, "process", marks=pytest.mark.slow),  # the group's Ctrl-C covers the handler
     # With Ray, what must be left is also the local cluster: GCS, raylet, agents and actors.
     pytest.param(signal.SIGTERM, False, 143, "ray", marks=[NEEDS_RAY, pytest.mark.slow]),  # the handler is the process case's
     pytest.param(signal.SIGINT, True, 130, "ray", marks=NEEDS_RAY)],
)
def test_signal_stops_within_10s_with_checkpoint_and_nothing_left(tmp_path, sig, group, code, backend):
    run_dir, shm = tmp_path / "run", shm_entries()
    nice = 5 if backend == "process" else 0
    proc = launch(run_dir, "total_frames=100000", f"collector.backend={backend}", "ray.num_cpus=2", f"collector.nice={nice}")
    try:
        wait_for_claims(run_dir, 800, proc, timeout=180)  # past init_random_frames=400: workers up, updates running
        descendants = workers_of(proc)
        assert len(descendants) >= 2
        if nice:  # the workers yield to the learner, which keeps its own priority
            deadline = time.monotonic() + 30  # one worker may still be building its envs
            while any(p.nice() != nice for p in descendants) and time.monotonic() < deadline:
                time.sleep(0.2)
            assert [p.nice() for p in descendants] == [nice] * len(descendants)
            assert psutil.Process(proc.pid).nice() == 0
        start = time.monotonic()
        os.killpg(proc.pid, sig) if group else proc.send_signal(sig)
        assert proc.wait(timeout=30) == code, stderr_of(proc)[-2000:]
        assert time.monotonic() - start < 10
        gone, alive = psutil.wait_procs(descendants, timeout=5)
        assert not alive, alive
        assert Checkpointer(run_dir / "checkpoints").latest() is not None
        assert not any((run_dir / "checkpoints").glob(".tmp-*"))
        assert json.loads((run_dir / "summary.json").read_text())["exit_code"] == code
        assert not leaked_shm(shm), leaked_shm(shm)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.parametrize(
    "signals, when, code",
    [((signal.SIGTERM,), "start-up", 143),  # the workers are still being spawned
     ((signal.SIGINT, signal.SIGINT), "running", 130),  # Ctrl-C twice: the second one waits its turn
     # the terminal closed: SIGTERM's path (pipeline/signals.py), stopped at start-up and while running by default
     pytest.param((signal.SIGHUP,), "running", 129, marks=pytest.mark.slow)],
)
def test_signals_at_other_moments_end_with_a_summary_and_nothing_left(tmp_path, signals, when, code):
    run_dir, shm = tmp_path / "run", shm_entries()
    proc = launch(run_dir, "total_frames=100000", *LIGHT)
    try:
        if when == "start-up":  # the collector's workers exist, none has reported ready
            deadline = time.monotonic() + 60
            while not worker_pids(proc.pid) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)
        else:
            wait_for_claims(run_dir, 800, proc)
        descendants = workers_of(proc)
        for sig in signals:
            proc.send_signal(sig)
            time.sleep(0.3)
        assert proc.wait(timeout=60) == code, stderr_of(proc)[-2000:]
        gone, alive = psutil.wait_procs(descendants, timeout=5)
        assert not alive, alive
        assert summary_of(run_dir)["exit_code"] == code
        assert Checkpointer(run_dir / "checkpoints").latest() is not None
        assert "Traceback" not in stderr_of(proc), stderr_of(proc)[-2000:]
        assert not leaked_shm(shm), leaked_shm(shm)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_soak_with_periodic_worker_kills_keeps_memory_fds_and_threads_flat(tmp_path):
    """Minutes of training with a worker SIGKILLed every 20 s, six times, then Ctrl-C: the
    learner's resident memory grows < 10% after warm-up; file descriptors and threads do not
    grow. Timed by the clock, not by frames: a faster machine would otherwise end the run before
    its kills."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, "total_frames=10000000", "eval_every=100000000", "collector.max_worker_restarts=100",
                  "replay.capacity=100000")
    try:
        wait_for_claims(run_dir, 3000, proc, timeout=300)
        main = psutil.Process(proc.pid)
        samples, kills = [], 0
        while proc.poll() is None and kills < 6:
            time.sleep(12)
            victims = workers_of(proc)
            if proc.poll() is not None or not victims:
                break
            random.choice(victims).kill()
            kills += 1
            time.sleep(8)  # the restart has settled
            samples.append((main.memory_info().rss, main.num_fds(), main.num_threads()))
        proc.send_signal(signal.SIGINT)
        assert proc.wait(120) == 130, stderr_of(proc)[-3000:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    summary = summary_of(run_dir)
    assert summary["worker_restarts"] == kills == 6, (summary, kills)
    (rss0, fds0, threads0), (rss1, fds1, threads1) = samples[1], samples[-1]
    print(f"soak: {kills} kills, rss {rss0 / 2**20:.0f} -> {rss1 / 2**20:.0f} MiB, fds {fds0} -> {fds1}, threads {threads0} -> {threads1}")
    assert rss1 < 1.10 * rss0 and fds1 <= fds0 + 2 and threads1 <= threads0 + 2, samples


@pytest.mark.slow  # the default suite's 10 minutes; one hung worker is in the default suite
def test_workers_that_all_hang_while_the_learner_waits_are_restarted(tmp_path):
    """TorchRL waits forever for a batch from live but stopped workers; the learner gives up
    after collector.batch_timeout_s and restarts them."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, "total_frames=1200", "eval_every=100000", "init_random_frames=1000", *LIGHT,
                  "collector.batch_timeout_s=5")
    try:
        wait_for_claims(run_dir, 400, proc)  # still in the random warm-up: no weight push to time out
        suspended_at = time.time()
        for worker in workers_of(proc):
            worker.suspend()
        finish(proc, 240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    summary = summary_of(run_dir)
    assert summary["worker_restarts"] == 1 and summary["frames"] == 1200, summary
    failure = summary["worker_failures"][0]
    assert "delivered a batch within 5 s" in failure["reason"]
    assert suspended_at + 3 < failure["detected_at"] < suspended_at + 5 + 20, failure  # when it was seen, not when the wait began


def test_a_collected_weight_sync_scheme_sends_nothing_to_the_workers():
    """TorchRL's scheme stops every worker from ``__del__``. In a worker that failed during start-up,
    that ``Queue.put`` deadlocked inside garbage collection. Ours leaves it to ``shutdown_collector``."""
    import gc
    from queue import Empty

    from torchrl.weight_update import SharedMemWeightSyncScheme

    from collectors.supervisor import BoundedWeightSync

    ctx = multiprocessing.get_context("spawn")
    ours_queue, theirs_queue = ctx.Queue(), ctx.Queue()
    ours = BoundedWeightSync(1.0)
    ours._instruction_queues = {0: ours_queue}
    theirs = SharedMemWeightSyncScheme(strategy="tensordict", sync=True)
    theirs._instruction_queues = {0: theirs_queue}
    del ours, theirs
    gc.collect()
    with pytest.raises(ValueError, match="closed"):  # TorchRL's: "stop" sent, then the queue closed
        theirs_queue.get(timeout=0.5)
    with pytest.raises(Empty):  # ours: nothing sent, the queue still open
        ours_queue.get(timeout=0.5)


@pytest.mark.slow
def test_a_worker_never_runs_at_a_higher_priority_than_the_learner_it_inherits(tmp_path):
    """Under ``nice 5``, collector.nice=0 keeps the worker at 5: lowering it would need privileges
    (and the worker would die on EPERM as a normal user)."""
    script = (
        "import os, sys; from pathlib import Path; from collectors.envs import make_env, WorkerSpec\n"
        "for n in (0, 7):\n"
        f"    make_env('Pendulum-v1', 1, WorkerSpec(0, Path({str(tmp_path)!r}), 'stop', os.getppid(), n))\n"
        "    print(os.getpriority(os.PRIO_PROCESS, 0))\n"
    )
    out = subprocess.run(["nice", "-n", "5", sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["5", "7"], out.stderr[-2000:]
