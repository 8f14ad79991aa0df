"""The ``offpolicy`` command: ``train``, ``eval``, ``bench`` and ``learning``."""

from __future__ import annotations

import atexit
import logging
import multiprocessing
import os
import sys
from pathlib import Path

from collectors.warm import START_METHODS, warm_up
from pipeline.arguments import Parser, positive_int

USAGE = """usage: offpolicy train [key=value ...]   train (Hydra-style overrides, e.g. algo=td3 env=HalfCheetah-v5)
       offpolicy eval RUN_DIR [--episodes N] [--seed S] [--video FILE.mp4] [loss=.. env=..]   evaluate a run's latest checkpoint deterministically
       offpolicy export RUN_DIR --format onnx|pt2 [--out FILE]   the deterministic actor as ONNX or torch.export, checked
       offpolicy bench [--parts ..] [--quick] [--json FILE]   simulator, collection, learner and end-to-end speed
       offpolicy learning [--envs ..] [--algos ..] [--seeds ..]   the learning benchmark: grid, table, plots"""


def _train_help() -> str:
    from pipeline.algos import ALGORITHMS
    from pipeline.config import dotlist, field_docs, presets

    rows = [f"  {name:<28} {doc} (default: {default!r})" for name, default, doc in field_docs()]
    groups = [f"  algo={name:<23} {' '.join(f'algo.{k}={v!r}' for k, v in a.defaults.items()) or 'the defaults below'}"
              for name, a in ALGORITHMS.items()]
    chosen = [f"  algo={algo} env={env}: {dotlist(settings)}" for algo, env, settings in presets()]
    return ("usage: offpolicy train [key=value ...]\n\nGroups (each algo option's own values):\n" + "\n".join(groups)
            + "\n\nPresets (configs/presets/<algo>/<env>.yaml, applied unless preset=none; the command line's values "
            "win):\n" + "\n".join(chosen) + "\n\nFields:\n" + "\n".join(rows))


def _fail(message: str, code: int = 2) -> int:
    print(f"offpolicy: error: {message}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:  # in imports or set-up, before a run's own handlers: nothing started yet
        return _fail("interrupted", 130)


def _main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "train":
        if any(a in ("-h", "--help") for a in rest):
            print(_train_help())
            return 0
        return _train(rest)
    if command == "eval":
        return _eval(rest)
    if command == "export":
        return _export(rest)
    if command == "bench":
        from pipeline.bench.cli import main as bench

        return bench(rest)
    if command == "learning":
        from pipeline.bench.learning import main as learning

        return learning(rest)
    return _fail(f"unknown command {command!r}\n{USAGE}")


def _train(overrides: list[str]) -> int:
    from pipeline.api import train
    from pipeline.config import ConfigError
    from pipeline.signals import StopSignals
    from pipeline.training import strict_json

    StopSignals.process_ends_with_run = True
    try:
        summary = train(overrides)
    except ConfigError as err:
        return _fail(str(err))
    print(strict_json({k: summary[k] for k in ("frames", "updates", "wall_time_s", "eval_return_mean")}))
    if summary["run_dir"] is None:
        print("no run folder kept: the workers never started")
    else:
        print(f"logs: {summary['run_dir']}/tb  checkpoint: {summary['checkpoint']}  summary: {summary['run_dir']}/summary.json")
    if summary["error"]:
        print(f"offpolicy: error: {summary['error']}", file=sys.stderr)
    elif summary["stopped_by"]:
        print(f"offpolicy: stopped by {summary['stopped_by']} at {summary['frames']} frames and {summary['updates']} "
              f"updates; continue with: offpolicy train resume={summary['run_dir']}", file=sys.stderr)
    return summary["exit_code"]


def _run_parser(prog: str) -> Parser:
    """RUN_DIR, a checkpoint of it, and the modules its config names, vouched for."""
    parser = Parser(prog=prog)
    parser.add_argument("run_dir")
    parser.add_argument("--checkpoint", default=None, help="a step-N folder of RUN_DIR/checkpoints (default: the newest that verifies)")
    parser.add_argument("--force", action="store_true", help="replace an output file that exists")
    parser.add_argument("imports", nargs="*", metavar="loss=MODULE:CLASS | env=MODULE:ID",
                        help="the custom loss or env module the run's config names, vouched for: a run folder "
                             "alone never makes offpolicy import code")
    return parser


def _imports(parser: Parser, imports: list[str]) -> tuple[str, ...]:
    bad = [a for a in imports if a.partition("=")[0] not in ("loss", "env") or not a.partition("=")[2]]
    if bad:
        parser.error(f"{bad[0]!r}: only loss=MODULE:CLASS and env=MODULE:ID are accepted after RUN_DIR")
    return tuple(imports)


def _eval(args: list[str]) -> int:
    parser = _run_parser("offpolicy eval")
    parser.add_argument("--episodes", type=positive_int, default=None, help="episodes to average (default: the run's eval_episodes)")
    parser.add_argument("--seed", type=int, default=None, help="the evaluation envs' seed (default: the run's own, "
                        "so the checkpoint a run evaluated last gives that evaluation's figure)")
    parser.add_argument("--video", default=None, metavar="FILE.mp4", help="write the first episode(s) as an MP4, the return burned in")
    parser.add_argument("--video-episodes", type=positive_int, default=1, help="episodes written with --video (FILE-2.mp4, ...)")
    ns = parser.parse_intermixed_args(args)
    imports = _imports(parser, ns.imports)
    from collectors.envs import EnvError
    from pipeline.api import RunError, evaluate
    from pipeline.config import ConfigError

    try:
        r = evaluate(Path(ns.run_dir), ns.episodes, ns.seed, ns.checkpoint, imports, ns.video, ns.video_episodes, ns.force)
    except (ConfigError, EnvError, RunError) as err:
        return _fail(str(err))
    if len(r.returns) > 1:
        spread = (f"over {len(r.returns)} episodes: {r.mean:.2f} ± {r.std:.2f} (std; standard error of the mean "
                  f"{r.stderr:.2f})")
    else:
        spread = f"over 1 episode: {r.mean:.2f} (one episode has no spread; --episodes 10 gives one)"
    print(f"eval return {spread}, seed {r.seed}, checkpoint {r.checkpoint} at {r.frames} frames")
    if r.run_eval_return is not None:
        print(f"the run's own evaluation of this checkpoint: {r.run_eval_return:.2f}")
    for path in r.videos:
        print(f"video: {path}")
    return 0


def _export(args: list[str]) -> int:
    from pipeline.export import FORMATS, SAMPLES

    parser = _run_parser("offpolicy export")
    parser.add_argument("--format", required=True, choices=list(FORMATS), help="onnx (onnxruntime, C++, TensorRT) or "
                        "pt2 (torch.export.load)")
    parser.add_argument("--out", default=None, help="the file to write (default: RUN_DIR/policy.onnx or .pt2), "
                        "its sidecar beside it as FILE.json")
    ns = parser.parse_intermixed_args(args)
    imports = _imports(parser, ns.imports)
    from collectors.envs import EnvError
    from pipeline.api import RunError, export_policy
    from pipeline.config import ConfigError

    try:
        meta = export_policy(Path(ns.run_dir), ns.format, ns.out, ns.force, ns.checkpoint, imports)
    except (ConfigError, EnvError, RunError) as err:
        return _fail(str(err))
    check = meta["check"]
    out = Path(ns.out) if ns.out else Path(ns.run_dir) / meta["file"]
    print(f"exported {meta['algo']} on {meta['env']} ({meta['policy']}) as {ns.format}: {out} (sidecar {out}.json); "
          f"max |Δ| against the checkpoint's actor {check['max_abs_diff']:.2e} over {check['observations']} "
          f"observations from the {check['from']} (of {SAMPLES} asked)")
    return 0


def entry() -> None:
    """The ``offpolicy`` command: the fork server started first, ``main()``, then an exit that
    skips the interpreter's teardown.

    The server's imports (torch, the envs) run beside the learner's own, and this module imports
    nothing heavy before it: on 2 cores both finish in about the time one would take.

    With torch loaded, freeing every module at exit takes 2–3 s of CPU and holds nothing of the
    run's: its files are closed and flushed by then. The ``atexit`` handlers still run first
    (``multiprocessing``'s, which ends its children and unlinks their semaphores; logging's).
    """
    if _forks_workers(sys.argv[1:]):
        multiprocessing.set_start_method(START_METHODS[0], force=True)  # the process's, for its whole life
        warm_up(START_METHODS[0])
    code = main()
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _forks_workers(argv: list[str]) -> bool:
    """Whether ``offpolicy train ARGV`` will fork its workers (the default start method, the
    process backend), read from the command line before it is parsed (and checked) in full."""
    settings = dict(a.partition("=")[::2] for a in argv[1:] if "=" in a)
    return (argv[:1] == ["train"] and not {"-h", "--help"} & set(argv)
            and settings.get("collector.start_method", START_METHODS[0]) == START_METHODS[0]
            and settings.get("collector.backend", "process") == "process")


if __name__ == "__main__":
    entry()
