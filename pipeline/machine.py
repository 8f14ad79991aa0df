"""The defaults a machine chooses: the collection shape and compilation, from its core count.

At UTD 1 the learner is the bottleneck: a SAC update costs far more CPU than collecting the
frame it is owed from a vector env. So the collection should take as little of the learner's
CPU as it can. Each step of a TorchRL collector has a fixed cost whatever its batch, and every
wake-up of a worker takes a core from one of the learner's threads at an OpenMP barrier; one
worker stepping a vector env pays that once for all its envs. How many envs is a question of
learning more than of speed: an env's episode spans as many updates as the worker has envs, and
SAC on HalfCheetah-v5 at 100k frames learned best with few of them (4 envs 5188 ± 678 over five
seeds, 16 envs 4845 ± 421, 64 envs 4177 ± 268 over three;
docs/results/learning-envs-per-worker-2026-12-22.md), while 4 envs ran within the machine's
drift of 16 (docs/results/default-shape-2026-12-22.md; docs/decisions.md, "4 envs a worker").
More workers help only where collection is the bottleneck, on machines with cores to spare.

Compilation pays from the updates it speeds up, and costs its time at the start (less when
Inductor's cache on disk holds the same update from an earlier run): it is chosen on a CPU
learner when the run has the updates to earn that back. The learner's threads are
measured while it runs (``threads=0``, pipeline/threads.py). Every choice is a field set to 0
(or null) by default; a value given on the command line is kept.
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

#: Envs one worker steps as a vector env when ``collector.envs_per_worker=0``.
ENVS_PER_WORKER = 4
#: Cores per worker when ``collector.workers=0``: one worker up to 15 cores, two from 16.
CORES_PER_WORKER = 8
#: The CPU update's compilation on 2 cores, in seconds, with Inductor's cache cold and with the
#: same update compiled before; and the seconds it then saves each update (SAC on
#: HalfCheetah-v5, B=256, 256 × 256: docs/results/compile-cost-2026-12-24.md).
COMPILE_S = {"cold": 11.4, "warm": 2.5}
SAVED_S = 0.00105


def compile_updates(warm: bool) -> int:
    """Updates a run needs before ``compile=null`` compiles a CPU learner: twice as many as pay
    back its compilation, cold or ``warm``."""
    return math.ceil(2 * COMPILE_S["warm" if warm else "cold"] / SAVED_S)


def compile_key(cfg) -> str:
    """What makes two runs' compiled updates the same graph: the torch version, the algorithm
    and loss, the env and its arguments (its shapes), the networks (the actor's σ mapping
    included) and the batch."""
    import torch

    a = cfg.algo
    text = f"{torch.__version__} {a.name} {cfg.loss} {cfg.env} {a.width}x{a.depth} B{a.batch_size} {cfg.replay.prioritized}"
    if cfg.env_kwargs:  # left out without them: the keys of earlier runs stay as they were
        text += f" {sorted(dict(cfg.env_kwargs).items())}"
    if getattr(a, "log_sigma_bounds", None) is not None:  # another actor head, so another graph
        text += f" log_sigma{list(a.log_sigma_bounds)}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def compiled_marker(cfg) -> Path:
    """A file in Inductor's cache folder that says this update was compiled there before."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    return Path(cache_dir()) / "offpolicy" / compile_key(cfg)


def cores() -> int:
    """The cores this process may run on (its affinity, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def choose_defaults(cfg, on_cuda: bool) -> str:
    """Fill ``cfg``'s machine-chosen fields (``collector.workers=0``, ``collector.envs_per_worker=0``,
    ``compile=null``) in place; returns the one line that says what was chosen, empty if nothing."""
    chosen = []
    collector = cfg.collector
    if collector.workers == 0:
        collector.workers = max(1, cores() // CORES_PER_WORKER)
        chosen.append(f"collector.workers={collector.workers}")
    if collector.envs_per_worker == 0:
        collector.envs_per_worker = ENVS_PER_WORKER
        chosen.append(f"collector.envs_per_worker={collector.envs_per_worker}")
    if cfg.compile is None:
        updates = max(0, cfg.total_frames - max(cfg.init_random_frames, cfg.algo.batch_size)) * cfg.utd_ratio
        cfg.compile = not on_cuda and updates >= compile_updates(warm=compiled_marker(cfg).exists())
        chosen.append(f"compile={str(cfg.compile).lower()}")
    if not chosen:
        return ""
    return (f"chosen for {cores()} cores{' and a GPU learner' if on_cuda else ''}: {' '.join(chosen)} "
            f"(each can be set on the command line)")

