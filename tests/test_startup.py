"""Workers forked from the warm fork server: what it holds, what the workers get from it."""

from __future__ import annotations

import os
import signal
import time

import psutil
import pytest
import torch

from collectors.processes import SHUTDOWN_S
from collectors.warm import PRELOAD, start_method, wait_ready, warm_up
from pipeline.checkpoint import Checkpointer, read_leaf
from helpers import children, launch, run, stderr_of, summary_of


def test_the_fork_server_is_a_fresh_interpreter_holding_no_thread_once_its_imports_are_done():
    """A fork copies one thread only: a lock that another thread held at the fork would stay
    locked in every worker. The server must also not be a fork of the learner (its tensors)."""
    pid = warm_up("forkserver")
    wait_ready("forkserver")
    server = psutil.Process(pid)
    assert server.ppid() == os.getpid()
    assert "from multiprocessing.forkserver import main" in " ".join(server.cmdline())  # exec'd, not forked
    assert server.num_threads() == 1
    maps = open(f"/proc/{pid}/maps").read()
    assert "libtorch" in maps and "mujoco" in maps, "the workers' imports are the server's"
    assert warm_up("forkserver") == pid, "one server serves every collector of the process"


def test_the_start_method_is_set_back_after_the_run():
    import multiprocessing

    before = multiprocessing.get_start_method(allow_none=True)
    with start_method("spawn"):
        assert multiprocessing.get_start_method() == "spawn"
    assert multiprocessing.get_start_method(allow_none=True) == before


@pytest.mark.parametrize("method", ["forkserver", pytest.param("spawn", marks=pytest.mark.slow)])
def test_workers_draw_their_own_uniform_warm_up_actions(tmp_path, method):
    """Workers forked from one server would share its random state: two workers would then
    send the same "random" actions. Either start method trains and draws its own."""
    summary = run(tmp_path, "total_frames=1000", "init_random_frames=800", f"collector.start_method={method}")
    assert summary["exit_code"] == 0 and summary["updates"] > 0, summary
    checkpoint = Checkpointer(tmp_path / "run" / "checkpoints").load_latest()
    actions = read_leaf(checkpoint, ("action",))[:800].flatten()
    assert len(torch.unique(actions)) == len(actions) == 800


def test_the_preloaded_modules_exist():
    """The server skips a module it cannot import without a word: a typo would only cost speed."""
    import importlib.util

    assert all(importlib.util.find_spec(name) is not None for name in PRELOAD)


def test_a_worker_that_cannot_stop_is_killed_within_the_bound_and_named(tmp_path, caplog):
    """The run's end waits at most ``SHUTDOWN_S`` for a worker: its last batch is in already."""
    summary = run(tmp_path, "env=fault_envs:HangOnClosePendulum-v0", "total_frames=1000", "eval_every=100000")
    assert summary["exit_code"] == 0 and summary["frames"] == 1000, summary
    assert "worker 0 was still running" in caplog.text or "worker 1 was still running" in caplog.text, caplog.text
    assert time.time() - summary["last_update_at"] < SHUTDOWN_S + 15  # not the hour its close() takes
    assert not children()


def test_sigint_during_the_first_compilation_ends_the_run_at_once_with_its_checkpoint(tmp_path):
    """Inductor's first compilation (a cold cache: tens of seconds on 2 cores) runs beside the
    loop, which takes a signal as ever: Ctrl-C used to wait for the compiled update to end."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, "compile=true", "total_frames=100000", "eval_every=100000",
                  env={"TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")})
    try:
        deadline = time.monotonic() + 120
        while "compiling the update" not in stderr_of(proc) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert "compiling the update" in stderr_of(proc), stderr_of(proc)[-2000:]
        time.sleep(1)
        assert "compiled in" not in stderr_of(proc), "the cache was warm: nothing to interrupt"
        start = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130, stderr_of(proc)[-2000:]
        assert time.monotonic() - start < 10
        assert Checkpointer(run_dir / "checkpoints").latest() is not None
        assert summary_of(run_dir)["updates"] == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.slow
def test_the_startup_bench_measures_a_restart_from_the_command():
    """``offpolicy bench --parts startup``: every figure measured, the worker it killed restarted."""
    from pipeline.bench.startup import bench_ready, bench_startup

    ready = bench_ready("Pendulum-v1", 1, "forkserver")
    assert 0 < ready["ready_s"] <= ready["first_batch_s"] < 60, ready
    run = bench_startup("Pendulum-v1", 1, "forkserver")
    assert run["exit_code"] == 0, run
    assert 0 < run["first_batch_s"] <= run["first_update_s"] < 60 and 0 < run["restart_s"] < 60, run
    assert 0 < run["shutdown_s"] < 30, run
    assert not children()
