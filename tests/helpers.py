"""Shared by the end-to-end tests: short trainings, the processes they leave, the gate's count."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil

from collectors.rate_limiter import claimed_frames as gate_claims
from collectors.warm import SERVER, is_worker
from pipeline.config import compose
from pipeline.training import train

TESTS = Path(__file__).resolve().parent
SUMMARY_KEYS = {
    "algo", "env", "frames", "updates", "wall_time_s", "env_frames_per_s",
    "updates_per_s", "utd_ratio", "eval_return_mean", "eval_return_std", "learner_threads",
    "updates_per_s_learning", "updates_per_s_steady", "env_frames_per_s_steady",
}
#: Small networks and short runs: past learning_starts, so updates really run. Two workers of one
#: env each, whatever the machine would choose: the tests kill, stop and restart workers.
FAST = ["algo.width=64", "init_random_frames=400", "eval_episodes=2", "logger.progress=false", "logger.log_every=200",
        "collector.workers=2", "collector.envs_per_worker=1", "collector.frames_per_batch=200", "compile=false"]


def run(tmp_path: Path, *overrides: str, name: str = "run") -> dict:
    cfg = compose([*FAST, f"run_dir={tmp_path / name}", *overrides])
    return train(cfg)


def command_line(p: psutil.Process) -> str:
    """``p``'s command line; "" once it has exited (a zombie has none), between listing and reading."""
    try:
        return " ".join(p.cmdline())
    except (psutil.NoSuchProcess, psutil.ZombieProcess):
        return ""


def _helper(p: psutil.Process, line: str) -> bool:
    """Multiprocessing's resource tracker, or its fork server (not a worker it forked: those
    carry its command line too, under it)."""
    if "multiprocessing.resource_tracker" in line:
        return True
    try:
        return SERVER in line and not is_worker(line, command_line(p.parent()))
    except (psutil.NoSuchProcess, AttributeError):  # no parent left
        return False


def _live(procs: list[psutil.Process]) -> list[tuple[psutil.Process, str]]:
    """Those of ``procs`` still running, with their command lines, less multiprocessing's
    resource tracker and fork server (each lives as long as its parent; a worker the server
    forked is still listed)."""
    lines = [(p, command_line(p)) for p in procs]
    return [(p, line) for p, line in lines if line and not _helper(p, line)]


def children() -> list[str]:
    """Live child processes of this one."""
    return [line for _, line in _live(psutil.Process().children(recursive=True))]


def claimed_frames(run_dir: Path) -> int:
    """Frames the workers have claimed from the rate limiter's gate (its state file)."""
    return gate_claims(run_dir / "insert_gate")


def wait_for_claims(run_dir: Path, frames: int, proc, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while claimed_frames(run_dir) < frames and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    if proc.poll() is not None:
        raise AssertionError(f"the run ended early: {stderr_of(proc)[-3000:]}")
    assert claimed_frames(run_dir) >= frames, "the run did not get going"


def launch(run_dir: Path, *overrides: str, env: dict | None = None) -> subprocess.Popen:
    """``python -m pipeline train`` in its own session (so a test can signal its group).

    Its stderr goes to a file beside the run (a pipe nobody reads would block it once full).
    """
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    log = open(run_dir.parent / f"{run_dir.name}-{time.monotonic_ns()}.stderr", "w+b")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", "train", *FAST, f"run_dir={run_dir}", *overrides],
        stdout=subprocess.DEVNULL, stderr=log, start_new_session=True,
        env={**os.environ, "PYTHONPATH": str(TESTS), **(env or {})},
    )
    proc.stderr_log = log
    return proc


def summary_of(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def stderr_of(proc: subprocess.Popen) -> str:
    proc.stderr_log.seek(0)
    return proc.stderr_log.read().decode(errors="replace")


def finish(proc: subprocess.Popen, timeout: float) -> str:
    """Wait for the run to end successfully; its stderr."""
    proc.wait(timeout)
    stderr = stderr_of(proc)
    assert proc.returncode == 0, stderr[-3000:]
    return stderr


def workers_of(proc: subprocess.Popen) -> list[psutil.Process]:
    return [p for p, _ in _live(psutil.Process(proc.pid).children(recursive=True))]


def shm_entries() -> set[str]:
    return set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()


def leaked_shm(before: set[str]) -> set[str]:
    """Entries of /dev/shm made since ``before`` that no live process maps: another job's
    semaphores (a learning run beside the tests) are mapped by its processes while they live;
    a leaked one is mapped by none. Matched by inode: glibc maps a semaphore under the temporary
    name it was created as."""
    new = {}
    for name in shm_entries() - before:
        try:
            new[os.stat(f"/dev/shm/{name}").st_ino] = name
        except FileNotFoundError:  # unlinked since the listing
            continue
    for maps in Path("/proc").glob("[0-9]*/maps"):
        try:
            text = maps.read_text()
        except OSError:  # the process ended, or is not ours to read
            continue
        for line in text.splitlines():
            fields = line.split(maxsplit=5)
            if len(fields) == 6 and "/dev/shm/" in fields[5]:
                new.pop(int(fields[4]), None)
    return set(new.values())
