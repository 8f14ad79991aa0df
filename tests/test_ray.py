"""collector.backend=ray on a local Ray cluster with 2 CPUs: training, a killed actor, a NaN from
an env, and the TorchRL defect the backend works around (Ctrl-C and SIGTERM: in
test_reliability.py, with the process backend's). Each run is a subprocess, so that every Ray
process it started can be checked for afterwards."""

from __future__ import annotations

import json
import os
import signal
import time
from functools import partial
from pathlib import Path

import psutil
import pytest
import torch

from helpers import command_line, finish, launch, leaked_shm, shm_entries, stderr_of, wait_for_claims, workers_of
from collectors.replay import make_replay_buffer
from pipeline.checkpoint import restore_buffer, verified
from pipeline.config import ConfigError, compose

pytest.importorskip("ray")

RAY = ["collector.backend=ray", "ray.num_cpus=2", "eval_every=100000"]


def ray_processes(proc) -> list[psutil.Process]:
    """The run's Ray processes (GCS, raylet, agents, actors): all descend from the driver."""
    return [p for p in workers_of(proc) if "ray" in command_line(p).lower()]


def actors_of(proc) -> list[psutil.Process]:
    return [p for p in ray_processes(proc) if command_line(p).startswith("ray::FaultReportingCollector")]


def run_to_end(run_dir: Path, *overrides: str, timeout: float = 240) -> dict:
    """A Ray run in a subprocess, to its end; its summary."""
    proc = launch(run_dir, *RAY, *overrides)
    try:
        finish(proc, timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return json.loads((run_dir / "summary.json").read_text())


def assert_all_gone(processes: list[psutil.Process], timeout: float) -> None:
    gone, alive = psutil.wait_procs(processes, timeout=timeout)
    assert not alive, [command_line(p)[:80] for p in alive]


@pytest.mark.slow  # the default run trains on Ray in its signal and NaN tests
def test_sac_trains_on_ray_and_survives_a_killed_actor(tmp_path):
    """Past the warm-up, updates run, the weights reach the actors (the policy version recorded
    in the collected frames advances), a SIGKILLed actor is restarted, summary.json is written,
    and no Ray process outlives the run."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, *RAY, "total_frames=2400", "publish_every=50")
    try:
        wait_for_claims(run_dir, 1000, proc, timeout=180)  # past init_random_frames=400
        ray_procs = ray_processes(proc)
        victim = actors_of(proc)[0]
        victim.kill()
        stderr = finish(proc, 240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["exit_code"] == 0 and summary["frames"] == 2400 == summary["buffer_size"], summary
    assert summary["updates"] >= 2400 - 400 - 2 * 2 * 200, summary
    assert summary["worker_restarts"] == 1 and "died" in summary["worker_failures"][0]["reason"], stderr[-2000:]
    rb = make_replay_buffer(1_000_000, 256, tmp_path / "scan")
    restore_buffer(verified(Path(summary["checkpoint"])), rb)
    versions = rb.storage[: len(rb)].get("policy_version")
    # An actor applies new weights between two 200-frame batches: 4 publications apart here.
    assert len(torch.unique(versions)) > 5 and versions.max() > summary["policy_version"] / 2, torch.unique(versions)
    assert_all_gone(ray_procs, timeout=10)


@pytest.mark.slow
def test_sigkill_of_the_learner_leaves_no_ray_process_within_90s(tmp_path):
    """Ray ends the actors, the raylet and GCS with their driver at once; its dashboard and
    runtime-env agents wait out a GCS timeout first (measured: about 60 s)."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, *RAY, "total_frames=100000")
    try:
        wait_for_claims(run_dir, 800, proc, timeout=180)
        ray_procs = ray_processes(proc)
        actors = actors_of(proc)
        proc.kill()
        proc.wait(10)
        assert_all_gone(actors, timeout=10)
        assert_all_gone(ray_procs, timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.slow
def test_sync_ray_workers_with_batched_envs_train(tmp_path):
    summary = run_to_end(tmp_path / "run", "total_frames=1600", "collector.sync=true", "collector.envs_per_worker=2")
    assert summary["frames"] == 1600 == summary["buffer_size"] and summary["updates"] >= 1600 - 400 - 2 * 2 * 200, summary


def test_nan_from_an_env_in_an_actor_stops_the_run_naming_it(tmp_path):
    run_dir = tmp_path / "run"
    proc = launch(run_dir, *RAY, "env=fault_envs:NaNRewardPendulum-v0", "total_frames=1600", env={"FAULT_STEP": "150"})
    try:
        proc.wait(180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert proc.returncode == 1 and summary["worker_restarts"] == 0, stderr_of(proc)[-2000:]
    assert "NonFiniteError: non-finite reward nan from worker" in summary["error"], summary["error"]
    assert "step 150" in summary["error"] and "collectors/guard.py" in stderr_of(proc)  # the actor's traceback


@pytest.mark.slow
def test_torchrl_ray_collector_stalls_with_endless_total_frames():
    """The TorchRL 0.14.1 defect our backend works around: ``RayCollector.start()`` with
    ``total_frames=-1`` writes one batch per actor into its Ray-hosted buffer, then nothing.
    (The training test above collects 2400 frames from 2 actors of 200-frame batches.)
    If this starts failing, TorchRL fixed it, and ``collectors/ray_workers.py`` can say so.
    Its actors, ended by ``ray.shutdown()``, also leave semaphores in /dev/shm that no process
    maps (offpolicy's Ray backend, tested above, leaves none): they are removed here, so that
    the suite's check of /dev/shm keeps judging offpolicy's own processes."""
    import ray
    from torchrl.collectors.distributed import RayCollector
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from collectors.envs import env_factory

    before = shm_entries()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        buffer = ReplayBuffer(
            storage=partial(LazyTensorStorage, 10_000), batch_size=8, service_backend="ray",
            service_backend_options={"remote_config": {"num_cpus": 0}},
        )
        collector = RayCollector(
            [env_factory("Pendulum-v1")] * 2, None, collector_class="single", frames_per_batch=100,
            total_frames=-1, replay_buffer=buffer, remote_configs={"num_cpus": 1},
        )
        collector.start()
        sizes = []
        for _ in range(40):
            time.sleep(0.5)
            sizes.append(len(buffer))
            if len(sizes) > 10 and sizes[-1] == sizes[-10] > 0:
                break
        collector.shutdown()
    finally:
        ray.shutdown()
        deadline = time.monotonic() + 5  # the actors' processes exit a moment after
        while time.monotonic() < deadline and not leaked_shm(before):
            time.sleep(0.2)
        for name in leaked_shm(before):
            os.unlink(f"/dev/shm/{name}")
    assert sizes[-1] == 2 * 100, sizes


def test_ray_backend_without_ray_says_how_to_install_it(monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else find_spec(name, *a))
    with pytest.raises(ConfigError, match=r"pip install 'ray>=2.40,<3'"):
        compose(["collector.backend=ray"])


def test_no_cluster_at_the_address_is_one_line(tmp_path):
    proc = launch(tmp_path / "run", "collector.backend=ray", "ray.address=127.0.0.1:1")
    assert proc.wait(120) == 2
    lines = [line for line in stderr_of(proc).splitlines() if line.strip()]
    assert lines[-1].startswith("offpolicy: error: ray.address: no Ray cluster reachable at '127.0.0.1:1'"), lines[-5:]
    assert "Traceback" not in stderr_of(proc)


def test_more_actors_than_the_cluster_has_cpus_is_one_line(tmp_path):
    """Ray would leave the second actor pending forever (and TorchRL's set_seed wait with it)."""
    proc = launch(tmp_path / "run", "collector.backend=ray", "ray.num_cpus=1")
    assert proc.wait(120) == 2
    last = [line for line in stderr_of(proc).splitlines() if line.strip()][-1]
    assert last.startswith("offpolicy: error: ray.cpus_per_worker: 2 actors × 1 CPUs need 2, the Ray cluster has 1"), last


@pytest.mark.slow
def test_ray_actors_batches_become_n_step_transitions_in_a_prioritized_buffer(tmp_path):
    """The learner makes each actor's n-step windows (one stream per actor and env, across its
    batches) and owns the priorities."""
    from test_nstep import ENV, GAMMA, check_targets, stored_rows

    run_dir = tmp_path / "run"
    summary = run_to_end(run_dir, f"env={ENV}", "replay.n_step=3", f"algo.gamma={GAMMA}", "replay.prioritized=true",
                         "collector.envs_per_worker=2", "collector.frames_per_batch=4", "algo.batch_size=32",
                         "init_random_frames=100", "total_frames=600")
    assert summary["exit_code"] == 0 and summary["frames"] >= 600 and summary["updates"] > 0, summary
    rows = stored_rows(run_dir, tmp_path)
    check_targets(rows, 3)
    assert summary["frames"] - len(rows) == 2 * 2 * 3, "each actor's 2 envs hold back 3 frames"
    priorities = (Path(summary["checkpoint"]) / "buffer/priorities.bin").read_bytes()
    assert len(set(torch.frombuffer(bytearray(priorities), dtype=torch.float64).tolist())) > len(rows) // 2
