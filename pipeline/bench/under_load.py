"""``offpolicy bench --parts under-load``: the default job alone and beside busy processes, as
a second experiment or a notebook on the same machine would leave it."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from pipeline.bench.measure import Report, settle

#: A CPU-bound process that never sleeps: a second experiment or a notebook on the same machine.
BUSY_LOOP = "while True: pass"


def bench_under_load(busy: int, frames: int, overrides: tuple[str, ...] = ()) -> dict:
    """The default job (``offpolicy train`` with only ``total_frames`` and a run folder set),
    run as a user runs it, beside ``busy`` CPU-bound processes; its summary's rates."""
    import subprocess
    import sys

    loops = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(busy)]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run_dir = Path(tmp) / "run"
            subprocess.run([sys.executable, "-m", "pipeline", "train", f"total_frames={frames}", f"run_dir={run_dir}",
                            "logger.progress=false", *overrides], check=True, capture_output=True, timeout=3600)
            summary = json.loads((run_dir / "summary.json").read_text())
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()
    settle()
    keys = ("updates_per_s", "updates_per_s_learning", "updates_per_s_steady", "env_frames_per_s", "learner_threads",
            "learner_threads_used")
    return {"busy": busy, "frames": frames, "overrides": list(overrides), **{k: summary[k] for k in keys}}


def part(args, report: Report) -> None:
    """The default job alone and beside busy processes."""
    alone = bench_under_load(0, args.under_load_frames)
    loaded = [bench_under_load(n, args.under_load_frames) for n in args.busy]
    report.add(f"Under load (the default job, {args.under_load_frames} frames; steady updates/s): alone "
               f"{alone['updates_per_s_steady']:.1f}; " + "; ".join(
                   f"beside {r['busy']} busy {'process' if r['busy'] == 1 else 'processes'} "
                   f"{r['updates_per_s_steady']:.1f} ({r['updates_per_s_steady'] / alone['updates_per_s_steady']:.0%})"
                   for r in loaded), under_load=[alone, *loaded])
