"""``offpolicy bench --parts replay``: what prioritized replay costs an update, against uniform."""

from __future__ import annotations

import statistics
import tempfile
from functools import partial
from pathlib import Path

import torch

from pipeline.bench.learner import make_bench_learner, synthetic_batch
from pipeline.bench.measure import Report, interleaved_rounds, settle


def bench_replay(algo: str, batch_size: int, frames: int = 100_000, rounds: int = 5, updates_per_round: int = 100) -> dict:
    """Learner updates/s drawing its batches from the shared buffer, uniform and prioritized side
    by side (interleaved rounds, one learner): what prioritized replay costs an update.

    Each update samples (a gather of ``replay.sample_ahead`` batches every 8th, from the
    sum-tree when prioritized), trains, and for prioritized replay writes the batch's td errors
    back into the tree; one new frame an update arrives, as at UTD 1, and is marked at the next
    sample.
    """
    from collectors.replay import BatchesAhead, make_replay_buffer

    cpu = torch.device("cpu")
    learner = make_bench_learner(algo, "offpolicy", False, cpu)
    rows = synthetic_batch(frames, cpu)

    def update(replay_buffer, sample, prioritized: bool) -> None:
        replay_buffer.extend(rows[:1])
        batch = sample()
        learner.update(batch)
        if prioritized:
            replay_buffer.update_tensordict_priority(batch)

    updates = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind, priorities in (("uniform", None), ("prioritized", {"alpha": 0.6, "beta": 0.4, "eps": 1e-6})):
            replay_buffer = make_replay_buffer(frames + rounds * updates_per_round * 2, batch_size * 8,
                                               Path(tmp) / kind, priorities=priorities)
            replay_buffer.extend(rows)
            updates[kind] = partial(update, replay_buffer, BatchesAhead(replay_buffer, batch_size), priorities is not None)
        interleaved_rounds(updates, 1, 20)  # warm-up
        rates = {kind: [1 / s for s in each] for kind, each in interleaved_rounds(updates, rounds, updates_per_round).items()}
    uniform, prioritized = (statistics.median(rates[k]) for k in ("uniform", "prioritized"))
    return {"algo": algo, "batch_size": batch_size, "buffer_frames": frames, "uniform_updates_per_s": uniform,
            "prioritized_updates_per_s": prioritized, "cost": 1 - prioritized / uniform, "rounds": rates}


def part(args, report: Report) -> None:
    """Updates/s with uniform and prioritized replay, side by side."""
    settle()
    replay = [bench_replay(a, b) for a in args.algos for b in (args.batch_sizes or [256])]
    report.add("Replay (updates/s from the shared buffer, 100k frames, interleaved rounds):\n\n"
               "| algo | batch | uniform | prioritized | cost |\n|---|---|---|---|---|\n" + "\n".join(
                   f"| {r['algo']} | {r['batch_size']} | {r['uniform_updates_per_s']:.1f} | "
                   f"{r['prioritized_updates_per_s']:.1f} | {r['cost']:.1%} |" for r in replay), replay=replay)
