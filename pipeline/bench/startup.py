"""``offpolicy bench --parts startup``: for 1 to 8 workers and each start method, a collector's
readiness in the learner, then a short run's start-up, a worker's restart and the shutdown."""

from __future__ import annotations

import json
import os
import signal
import tempfile
import time
from functools import partial
from pathlib import Path

from collectors.envs import inspect_env
from collectors.warm import START_METHODS, start_method, worker_pids
from pipeline.bench.measure import Report, settle


def bench_startup(env_id: str, workers: int, start: str) -> dict:
    """One short ``offpolicy train`` from the command, its workers started by ``start``: seconds
    from the command to its first batch in the buffer and to its first update; one worker
    SIGKILLed once the learner trains, and the seconds from its failure being seen to the
    restarted workers' first batch; then from the last update to the process's exit (the final
    evaluation, of one episode, and checkpoint included)."""
    import subprocess
    import sys

    from collectors.rate_limiter import claimed_frames

    batch = 200
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        command = [sys.executable, "-m", "pipeline", "train", f"env={env_id}", f"run_dir={run_dir}",
                   f"collector.workers={workers}", "collector.envs_per_worker=1", f"collector.frames_per_batch={batch}",
                   f"collector.start_method={start}", f"init_random_frames={workers * batch}",
                   f"total_frames={workers * batch * 4}", "utd_ratio=0.25", "compile=false", "eval_every=1000000000", "eval_episodes=1",
                   "logger.progress=false"]
        launched = time.time()
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            while claimed_frames(run_dir / "insert_gate") <= workers * batch * 2 and proc.poll() is None:
                time.sleep(0.01)
            victims = worker_pids(proc.pid)
            if victims:
                os.kill(victims[0], signal.SIGKILL)
            proc.wait(timeout=600)
            exited = time.time()
        finally:
            if proc.poll() is None:
                proc.kill()
        summary = json.loads((run_dir / "summary.json").read_text())
    failure = (summary["worker_failures"] or [{}])[0]
    return {
        "env": env_id, "workers": workers, "start_method": start, "exit_code": summary["exit_code"],
        "first_batch_s": summary["first_batch_at"] - launched,
        "first_update_s": summary["first_update_at"] - launched,
        "restart_s": failure["recovered_at"] - failure["detected_at"] if "recovered_at" in failure else float("nan"),
        "shutdown_s": exited - summary["last_update_at"],
    }


def bench_ready(env_id: str, workers: int, start: str) -> dict:
    """Seconds from the learner asking for ``workers`` workers of 4 envs (the collector's
    constructor) to every one reporting ready, and to the first batch; the fork server already
    running, as it is by then in a run (it starts with the command)."""
    from collectors.envs import CollectionShape
    from collectors.processes import make_collector, shutdown_collector
    from collectors.replay import make_replay_buffer
    from collectors.supervisor import started
    from collectors.warm import wait_ready, warm_up
    from pipeline.builder import make_learner, make_loss, make_worker_policy
    from pipeline.config import compose

    cfg = compose([f"env={env_id}", "device=cpu", "compile=false"])
    info = inspect_env(env_id)
    policy = make_worker_policy(cfg, info, make_learner(cfg, make_loss(cfg, info)))
    with tempfile.TemporaryDirectory() as tmp, start_method(start):
        tmp = Path(tmp)
        replay_buffer = make_replay_buffer(10_000, 256, tmp / "buffer")
        (tmp / "faults").mkdir()
        warm_up(start)
        wait_ready(start)
        shape = CollectionShape(workers, 4, 256, False, init_random_frames=0, seed=0, start_method=start)
        asked = time.perf_counter()
        collector = started(partial(make_collector, env_id, policy, replay_buffer, shape, fault_dir=tmp / "faults"), 900)
        ready = time.perf_counter() - asked
        next(iter(collector))
        first = time.perf_counter() - asked
        shutdown_collector(collector)
    settle()
    return {"env": env_id, "workers": workers, "start_method": start, "ready_s": ready, "first_batch_s": first}


def part(args, report: Report) -> None:
    """For 1 to 8 workers and each start method: a collector's readiness in the learner, then a
    short run's start-up, restart and shutdown from the command."""
    ready = [bench_ready(args.env, workers, start) for workers in (1, 2, 4, 8) for start in START_METHODS]
    runs = [bench_startup(args.env, workers, start) for workers in (1, 2, 4, 8) for start in START_METHODS]
    rows = [f"| {r['start_method']} | {r['workers']} | {q['ready_s']:.2f} | {r['first_batch_s']:.1f} | "
            f"{r['first_update_s']:.1f} | {r['restart_s']:.1f} | {r['shutdown_s']:.2f} |" for q, r in zip(ready, runs)]
    report.add(f"Start-up ({args.env}, {os.cpu_count()} cores), seconds: the learner asking for the workers (4 "
               "envs each) to all of them ready; from the command to the first batch in the buffer and to the "
               "first update; a SIGKILLed worker's restart (its failure seen to the restarted workers' first "
               "batch); the last update to the process's exit (a final evaluation of one episode and the "
               "checkpoint included)\n\n"
               "| start method | workers | ready | first batch | first update | restart | shutdown |\n"
               "|---|---|---|---|---|---|---|\n" + "\n".join(rows), startup={"ready": ready, "runs": runs})
