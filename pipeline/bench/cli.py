"""``offpolicy bench``: the simulator limit, collection, the learner, and end to end, on one machine.

Each part is a module of this package, run in this order when ``--parts`` names it:
``simulator`` and ``collection`` (collection.py over simulator.py), ``collector-options``,
``learner``, ``replay``, ``end_to_end`` (e2e.py, after the learner part, which it runs too),
``ray`` (ray_backend.py), ``under-load``, ``peers``, ``startup``, ``compile`` (compilation.py)
and ``checkpoint``. Every part prints its figures and ratios into one report (measure.py); what
they are good enough for is the reader's call.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch

from collectors.envs import EnvError, inspect_env
from pipeline.algos import BENCHMARKED
from pipeline.arguments import Parser, positive_int
from pipeline.bench import (
    checkpoint,
    collection,
    compilation,
    e2e,
    learner,
    peers,
    ray_backend,
    replay,
    startup,
    under_load,
)
from pipeline.bench.measure import Report

#: What ``--parts`` takes.
PARTS = {"simulator", "collection", "collector-options", "learner", "replay", "end_to_end", "ray", "startup", "compile",
         "checkpoint", "under-load", "peers"}


def _e2e_frames(text: str) -> int:
    """Past the end-to-end runs' 256 frames of warm-up, with a middle half left to time."""
    frames = positive_int(text)
    if frames < 1000:
        raise argparse.ArgumentTypeError(f"must be >= 1000, got {frames}")
    return frames


def _sizes(text: str) -> list[int]:
    return [positive_int(size) for size in text.split(",")]


def _shapes(text: str) -> list[tuple[int, int]]:
    """``1x16,1x64``: (workers, envs per worker) pairs."""
    shapes = []
    for shape in text.split(","):
        workers, x, envs = shape.partition("x")
        if not x:
            raise argparse.ArgumentTypeError(f"not WORKERSxENVS: {shape!r}")
        shapes.append((positive_int(workers), positive_int(envs)))
    return shapes


def plot(collected: list[dict], learners: list[dict], path: Path) -> None:
    """Collection frames/s per configuration and learner updates/s per loss, as bars."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("no plot: matplotlib is missing (pip install -e '.[bench]')")
        return
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    left.bar([f"{r['workers']}w×{r['envs_per_worker']}e\n{'sync' if r['sync'] else 'async'}" for r in collected],
             [r["frames_per_s"] for r in collected])
    left.set_ylabel("frames/s into the buffer")
    left.set_title("collection")
    right.bar([f"{r['algo']} {r['impl']}\n{'compiled' if r['compiled'] else 'eager'} B{r['batch_size']}" for r in learners],
              [r["updates_per_s"] for r in learners])
    right.set_ylabel("updates/s")
    right.set_title("learner")
    right.tick_params(axis="x", labelrotation=90, labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str]) -> int:
    parser = Parser(prog="offpolicy bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="eager only, batch 256, fewer rounds")
    parser.add_argument("--json", help="write the results to this JSON file")
    parser.add_argument("--algos", default="sac,td3,ddpg")
    parser.add_argument("--batch-sizes", type=_sizes, default=None, help="comma-separated (default 256,1024; --quick 256)")
    parser.add_argument("--threads", type=positive_int, default=None, help="torch intra-op threads")
    parser.add_argument("--env", default="HalfCheetah-v5", help="env of the simulator, collection and end-to-end parts")
    parser.add_argument("--parts", default="simulator,collection,learner,end_to_end",
                        help="comma-separated; also replay (updates/s with uniform and prioritized replay), "
                             "peers (SB3, SBX, TorchRL's sota SAC and offpolicy with the defaults), "
                             "under-load (the default job alone and beside busy processes), "
                             "ray (the Ray backend, needs .[ray]), startup (a run's "
                             "start-up, a worker's restart and the shutdown, per start method), compile (the CPU update's "
                             "compilation, cold and warm, and what it saves), checkpoint (a checkpoint's write, verify and restore time), "
                             "collector-options (TorchRL's Collector over a free env under each of its options)")
    parser.add_argument("--checkpoint-frames", type=positive_int, default=1_000_000,
                        help="frames in the checkpoint part's buffer")
    parser.add_argument("--busy", type=_sizes, default=[1, 3],
                        help="the under-load part: how many busy processes beside the default job, each count a run")
    parser.add_argument("--under-load-frames", type=positive_int, default=12_000,
                        help="frames of each run of the under-load part (the default job's)")
    parser.add_argument("--repeats", type=positive_int, default=1,
                        help="rounds of the end-to-end runs, interleaved; each set-up reports its run of median steady rate")
    parser.add_argument("--e2e-frames", type=_e2e_frames, default=None,
                        help=f"frames of each end-to-end run (default {e2e.E2E_FRAMES:,}; --quick 1,000): a longer run "
                             "pays its start-up over more frames")
    parser.add_argument("--e2e-shapes", type=_shapes, default=None,
                        help="comma-separated WORKERSxENVS (e.g. 1x16,1x64): the end-to-end part's set-ups, in place of "
                             "the defaults and the batched shape")
    parser.add_argument("--e2e-compile", choices=("true", "false"), default=None,
                        help="compile the end-to-end runs of the defaults or of --e2e-shapes (default: as the defaults "
                             "choose for the run's length)")
    parser.add_argument("--peer-steps", type=positive_int, default=2000,
                        help="the peers part: updates each peer is timed over (TorchRL's script: the difference of its two runs)")
    parser.add_argument("--peer-rounds", type=positive_int, default=1,
                        help="the peers part: rounds of every peer and offpolicy; each ratio is the median of the rounds' own")
    parser.add_argument("--peer-frames", type=positive_int, default=24_000,
                        help="the peers part: frames of our run with the defaults (its steady rate is between the quarter marks)")
    parser.add_argument("--sota-sac", default=None,
                        help="the peers part: a folder with TorchRL's sota-implementations/sac (sac.py, utils.py, config.yaml)")
    parser.add_argument("--md", help="write the tables to this Markdown file")
    parser.add_argument("--plot", help="write the bar charts to this PNG file")
    args = parser.parse_args(argv)
    if args.e2e_frames is None:
        args.e2e_frames = 1000 if args.quick else e2e.E2E_FRAMES
    if args.e2e_compile is not None:
        args.e2e_compile = args.e2e_compile == "true"
    parts = set(args.parts.split(","))
    if parts - PARTS:
        parser.error(f"--parts: unknown part {sorted(parts - PARTS)[0]!r}; accepted: {', '.join(sorted(PARTS))}")
    args.algos = args.algos.split(",")
    unknown = [a for a in args.algos if a not in BENCHMARKED]
    if unknown:
        parser.error(f"--algos: unknown algo {unknown[0]!r}; accepted: {', '.join(BENCHMARKED)}")
    for flag, path in (("--json", args.json), ("--md", args.md), ("--plot", args.plot)):
        folder = Path(path).resolve().parent if path else None
        if folder is not None and not (folder.is_dir() and os.access(folder, os.W_OK)):
            parser.error(f"{flag}: {str(folder)!r} is not a folder this process can write to")  # before minutes of bench
    if "peers" in parts and args.sota_sac and not (Path(args.sota_sac) / "sac.py").is_file():
        parser.error(f"--sota-sac: {args.sota_sac!r} has no sac.py (a copy of pytorch/rl's sota-implementations/sac)")
    if parts - {"learner", "replay"}:  # every other part steps the env
        try:
            inspect_env(args.env)
        except EnvError as err:
            parser.error(str(err))
    if args.threads:
        torch.set_num_threads(args.threads)
    report = Report()
    if parts & {"simulator", "collection"}:
        collection.part(args, report, collection_too="collection" in parts)
    if "collector-options" in parts:
        collection.options_part(args, report)
    if parts & {"learner", "end_to_end"}:
        learner.part(args, report)
    for name, module in (("replay", replay), ("end_to_end", e2e), ("ray", ray_backend), ("under-load", under_load),
                         ("peers", peers), ("startup", startup), ("compile", compilation), ("checkpoint", checkpoint)):
        if name in parts:
            module.part(args, report)
    report.publish(args.md, args.json)
    if args.plot:
        plot(report.records.get("collection", []), report.records.get("learner", []), Path(args.plot))
    return 0
