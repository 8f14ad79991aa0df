"""``offpolicy bench --parts compile``: the CPU update's compilation, cold and warm, and what it
saves an update: what ``compile=null`` weighs."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import torch

from collectors.envs import inspect_env
from pipeline.bench.measure import Report
from pipeline.bench.simulator import in_fresh_processes


def bench_compile(env_id: str, updates: int = 500) -> dict:
    """Seconds the CPU update's compilation takes with Inductor's cache empty (cold) and after
    that (warm: the same update compiled before, by another process), and ms an update eager and
    compiled; each in a fresh process (dynamo's own caches empty), 1 thread, sampling included."""
    with tempfile.TemporaryDirectory() as cache:
        runs = {mode: in_fresh_processes(_compile_cost_into, (env_id, mode, cache, updates), f"compile ({mode})")[0]
                for mode in ("cold", "warm", "eager")}
    return {"env": env_id, "compile_cold_s": runs["cold"]["compile_s"], "compile_warm_s": runs["warm"]["compile_s"],
            "update_ms_eager": runs["eager"]["update_ms"], "update_ms_compiled": runs["warm"]["update_ms"]}


def _compile_cost_into(queue, env_id: str, mode: str, cache: str, updates: int) -> None:
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache
    from collectors.envs import make_env
    from collectors.replay import make_replay_buffer
    from pipeline.builder import make_learner, make_loss
    from pipeline.config import compose

    cfg = compose([f"env={env_id}", "device=cpu", f"compile={str(mode != 'eager').lower()}"])
    learner = make_learner(cfg, make_loss(cfg, inspect_env(env_id)))
    with tempfile.TemporaryDirectory() as tmp:
        replay_buffer = make_replay_buffer(10_000, cfg.algo.batch_size, Path(tmp) / "buffer")
        env = make_env(env_id, 1)
        replay_buffer.extend(env.rollout(1000, break_when_any_done=False).reshape(-1))
        batches = [replay_buffer.sample() for _ in range(updates + 2)]
        start = time.perf_counter()
        if learner.compile_ahead(batches[0]):
            learner.compiled(None)
        compile_s = time.perf_counter() - start
        torch.set_num_threads(1)
        for batch in batches[:2]:
            learner.update(batch)
        start = time.perf_counter()
        for batch in batches[2:2 + updates]:
            learner.update(batch)
        update_ms = 1000 * (time.perf_counter() - start) / len(batches[2:2 + updates])
    queue.put({"compile_s": compile_s, "update_ms": update_ms})


def part(args, report: Report) -> None:
    """The CPU update's compilation, cold and warm, and what it saves an update."""
    c = bench_compile(args.env)
    saved = c["update_ms_eager"] - c["update_ms_compiled"]
    payback = (f"paid back twice after {2 * c['compile_cold_s'] / saved * 1000:,.0f} updates cold, "
               f"{2 * c['compile_warm_s'] / saved * 1000:,.0f} warm" if saved > 0 else "never paid back")
    report.add(f"Compilation (SAC on {args.env}, B=256, 256 × 256, 1 thread): {c['compile_cold_s']:.1f} s with "
               f"Inductor's cache empty, {c['compile_warm_s']:.1f} s with the same update compiled before; "
               f"{c['update_ms_eager']:.2f} ms an update eager, {c['update_ms_compiled']:.2f} compiled "
               f"({saved:.2f} ms saved: {payback})", compile=c)
