"""The default job's update against the same learner's with the worker idle, in one process.

    python docs/bench/job_update.py [FRAMES] [UPDATES] [key=value ...]

Runs ``offpolicy train`` (HalfCheetah-v5, learning from the 1,000th frame, compiled on 2
threads, no evaluation or checkpoint) in this process, with every update timed. Every third worker batch after the first
3,000 updates, the loop pauses the job while the worker waits at the gate and times UPDATES
updates each of: the job's learner on fresh batches, the bench's learner (``make_bench_learner``)
on its synthetic batch, and the job's learner on one fixed batch. The phases interleave with the
job's own updates, so the machine's drift reaches them all alike.
"""

import statistics
import sys
import tempfile
import time

import torch

from pipeline import train as T
from pipeline.bench import make_bench_learner, synthetic_batch
from pipeline.config import compose
from pipeline.learner import Learner

durations: dict[str, list[float]] = {"job": [], "alone, fresh batches": [], "bench learner, synthetic batch": [],
                                     "alone, one fixed batch": [], "warm-up": []}
phase = ["job"]
state: dict = {"batches": 0, "bench": None}
update, train_due = Learner.update, T.TrainingRun.train_due


def timed_update(self, batch):
    start = time.perf_counter()
    out = update(self, batch)
    durations[phase[0]].append(time.perf_counter() - start)
    return out


def with_pauses(self):
    train_due(self)
    state["batches"] += 1
    if self.learner.updates < 3000 or state["batches"] % 3:
        return
    if state["bench"] is None:
        state["bench"], state["synthetic"] = make_bench_learner("sac", "ours", True, torch.device("cpu")), synthetic_batch(256, torch.device("cpu"))
        state["fixed"] = self.batches().clone()
        phase[0] = "warm-up"
        for _ in range(30):
            state["bench"].update(state["synthetic"])
            self.learner.update(state["fixed"])
    phase[0] = "warm-up"
    for _ in range(10):
        self.learner.update(self.batches())
    runs = {"alone, fresh batches": lambda: self.learner.update(self.batches()),
            "bench learner, synthetic batch": lambda: state["bench"].update(state["synthetic"]),
            "alone, one fixed batch": lambda: self.learner.update(state["fixed"])}
    for name, run in runs.items():
        phase[0] = name
        for _ in range(UPDATES):
            run()
    phase[0] = "job"


if __name__ == "__main__":
    FRAMES = int(sys.argv[1]) if len(sys.argv) > 1 else 30_000
    UPDATES = int(sys.argv[2]) if len(sys.argv) > 2 else 150
    Learner.update, T.TrainingRun.train_due = timed_update, with_pauses
    with tempfile.TemporaryDirectory() as tmp:
        T.train(compose(["env=HalfCheetah-v5", f"total_frames={FRAMES}", "init_random_frames=1000",
                         f"eval_every={10 * FRAMES}", f"checkpoint_every={10 * FRAMES}", f"run_dir={tmp}/run",
                         "logger.progress=false", "threads=2", "compile=true", *sys.argv[3:]]))
    durations["job"] = durations["job"][3000:]  # past the compilation and the first batches
    for name, seconds in durations.items():
        if name != "warm-up" and seconds:
            print(f"{name:32s} {len(seconds):6d} updates, median {1e3 * statistics.median(seconds):.3f} ms, "
                  f"mean {1e3 * statistics.fmean(seconds):.3f} ms")
