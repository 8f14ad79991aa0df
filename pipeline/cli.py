"""The ``offpolicy`` command: ``train``, ``eval``, ``bench`` and ``learning``."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from pipeline.algos import ALGORITHMS
from pipeline.arguments import Parser, positive_int
from pipeline.config import ConfigError, compose, field_docs

USAGE = """usage: offpolicy train [key=value ...]   train (Hydra-style overrides, e.g. algo=td3 env=HalfCheetah-v5)
       offpolicy eval RUN_DIR [--episodes N] [loss=.. env=..]   evaluate a run's latest checkpoint deterministically
       offpolicy bench [--parts ..] [--quick] [--json FILE]   simulator, collection, learner and end-to-end speed
       offpolicy learning [--envs ..] [--algos ..] [--seeds ..]   the learning benchmark: grid, table, plots"""


def _train_help() -> str:
    rows = [f"  {name:<28} {doc} (default: {default!r})" for name, default, doc in field_docs()]
    groups = [f"  algo={name:<23} {' '.join(f'algo.{k}={v!r}' for k, v in a.config.items()) or 'the defaults below'}"
              for name, a in ALGORITHMS.items()]
    return ("usage: offpolicy train [key=value ...]\n\nGroups (each algo option's own values):\n" + "\n".join(groups)
            + "\n\nFields:\n" + "\n".join(rows))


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
    if command == "bench":
        from pipeline.bench import main as bench

        return bench(rest)
    if command == "learning":
        from pipeline.learning import main as learning

        return learning(rest)
    return _fail(f"unknown command {command!r}\n{USAGE}")


def _train(overrides: list[str]) -> int:
    from collectors.envs import EnvError, inspect_env
    from pipeline.train import strict_json, train

    resume = next((o.split("=", 1)[1] for o in overrides if o.startswith("resume=")), "")
    try:
        if resume:
            saved = Path(resume) / "config.yaml"
            if not Path(resume).is_dir():
                return _fail(f"resume: {resume!r} does not exist" if not Path(resume).exists()
                             else f"resume: {resume!r} is not a run folder")
            if not saved.exists():
                return _fail(f"resume: {resume!r} has no config.yaml")
            cfg = compose(overrides, base=saved)
        else:
            cfg = compose(overrides)
        inspect_env(cfg.env)
        summary = train(cfg)
    except (ConfigError, EnvError) as err:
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


def _eval(args: list[str]) -> int:
    parser = Parser(prog="offpolicy eval")
    parser.add_argument("run_dir")
    parser.add_argument("--episodes", type=positive_int, default=None, help="episodes to average (default: eval_episodes)")
    parser.add_argument("imports", nargs="*", metavar="loss=MODULE:CLASS | env=MODULE:ID",
                        help="the custom loss or env module the run's config names, vouched for: a run folder "
                             "alone never makes eval import code")
    ns = parser.parse_intermixed_args(args)
    bad = [a for a in ns.imports if a.partition("=")[0] not in ("loss", "env") or not a.partition("=")[2]]
    if bad:
        parser.error(f"{bad[0]!r}: only loss=MODULE:CLASS and env=MODULE:ID are accepted after RUN_DIR")
    from collectors.envs import EnvError
    from pipeline.evaluate_run import evaluate_run

    try:
        mean, std, n, checkpoint = evaluate_run(Path(ns.run_dir), ns.episodes, tuple(ns.imports))
    except (ConfigError, EnvError, FileNotFoundError) as err:
        return _fail(str(err))
    print(f"eval return over {n} episodes: {mean:.2f} ± {std:.2f} (checkpoint {checkpoint})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
