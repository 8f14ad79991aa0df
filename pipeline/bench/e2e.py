"""``offpolicy bench --parts end_to_end``: a real SAC training at UTD 1: frames/s and updates/s,
against the learner part and against the learner alone right before and after it on the run's
threads, with the weight-push latency (publish → every worker's acknowledgment) and the policy lag
under load, and Stable-Baselines3's SAC at one update per step when it is installed (``.[bench]``).
"""

from __future__ import annotations

import statistics
import tempfile

import torch

from pipeline.bench.learner import learner_alone, learner_device
from pipeline.bench.measure import Report, settle
from pipeline.bench.peers import stable_baselines


def bench_end_to_end(
    env_id: str, frames: int, learner_rate: float, backend: str = "process", envs_per_worker: int | None = None,
    compile: bool | None = None, workers: int | None = None,
) -> dict:
    """A real SAC run at UTD 1 (warm-up of one batch only), against the learner-only rate, and
    against the learner alone right before and right after it on the run's threads: this
    machine's speed drifts within a minute, and their mean brackets the run.
    ``workers``, ``envs_per_worker``, ``compile``: the config's defaults (the machine's choice,
    pipeline/machine.py) when None; a given ``envs_per_worker`` takes the default
    frames_per_batch rounded up to whole steps. A compiled run is compared with the compiled
    learner alone (its compilation, a few seconds from Inductor's cache, counts in the run). The
    steady rates, over the middle half of the frames, leave out the start-up, the compilation and
    the last batches, which the learner trains with the workers stopped: the learner alone and
    Stable-Baselines3 are timed after their warm-up too."""
    from pipeline.config import CollectorConfig, compose
    from pipeline.training import train

    shape = [f"collector.workers={workers}"] if workers else []
    if envs_per_worker:
        fpb = -(-CollectorConfig().frames_per_batch // envs_per_worker) * envs_per_worker
        shape += [f"collector.envs_per_worker={envs_per_worker}", f"collector.frames_per_batch={fpb}"]
    if compile is not None:
        shape.append(f"compile={str(compile).lower()}")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose([*shape,
            f"env={env_id}", f"total_frames={frames}", "init_random_frames=256", f"eval_every={10 * frames}",
            f"checkpoint_every={10 * frames}", f"run_dir={tmp}/run", "logger.progress=false", "eval_episodes=1",
            f"collector.backend={backend}", "preset=none",  # the SAC of the papers, as SB3 beside it runs
        ])
        settle()
        before = learner_alone(torch.get_num_threads(), cfg.compile)  # the threads train() takes under threads=0
        summary = train(cfg)
    keys = ("env_frames_per_s", "updates_per_s", "updates_per_s_learning", "env_frames_per_s_steady",
            "updates_per_s_steady", "utd_ratio", "weight_push_ms_median", "weight_push_ms_p95", "policy_lag_mean",
            "learner_threads")
    result = {"env": env_id, "backend": backend, "workers": cfg.collector.workers,
              "envs_per_worker": cfg.collector.envs_per_worker, "frames_per_batch": cfg.collector.frames_per_batch,
              "compiled": cfg.compile, "frames": frames, **{k: summary[k] for k in keys},
              "learner_only_updates_per_s": learner_rate}
    result["fraction_of_learner_only"] = summary["updates_per_s"] / learner_rate
    settle()
    after = learner_alone(summary["learner_threads"], cfg.compile)
    result["learner_only_before_updates_per_s"] = before
    result["learner_only_same_threads_updates_per_s"] = after
    result["fraction_of_learner_only_same_threads"] = summary["updates_per_s"] / after
    result["fraction_of_learner_only_around"] = summary["updates_per_s"] / ((before + after) / 2)
    result["fraction_of_learner_only_around_steady"] = summary["updates_per_s_steady"] / ((before + after) / 2)
    result["fraction_of_learner_only_learning"] = summary["updates_per_s_learning"] / learner_rate
    return result


#: The end-to-end runs' hand-tuned shape beside the defaults, (workers, envs per worker): one
#: worker stepping a vector env of 64, the fewest wake-ups a frame (docs/performance.md).
BATCHED_SHAPE = (1, 64)
#: Frames of a full run's end-to-end runs: long enough that the start-up (the workers', a
#: compilation) is a small part of the run, so that a whole run's rate is what a long training sees.
E2E_FRAMES = 40_000


def _end_to_end_line(e2e: dict, sb3: float | None, quick: bool) -> str:
    return (
        f"end to end (SAC{', compiled' if e2e['compiled'] else ''}, {e2e['env']}, UTD 1, {e2e['frames']} frames, "
        f"{e2e['workers']} workers × {e2e['envs_per_worker']} env(s)): {e2e['env_frames_per_s']:.1f} frames/s, "
        f"{e2e['updates_per_s']:.1f} updates/s = {100 * e2e['fraction_of_learner_only']:.0f}% of the learner-only "
        f"{e2e['learner_only_updates_per_s']:.1f}, and {100 * e2e['fraction_of_learner_only_around']:.0f}% of the "
        f"learner alone right before and after on the run's {e2e['learner_threads']} thread(s) ({e2e['learner_only_before_updates_per_s']:.1f} and "
        f"{e2e['learner_only_same_threads_updates_per_s']:.1f}); "
        f"since its first update {e2e['updates_per_s_learning']:.1f} updates/s = "
        f"{100 * e2e['fraction_of_learner_only_learning']:.0f}% of the learner-only; over the middle half of its "
        f"frames {e2e['updates_per_s_steady']:.1f} updates/s = {100 * e2e['fraction_of_learner_only_around_steady']:.0f}% "
        f"of the learner alone around it; weight push median "
        f"{e2e['weight_push_ms_median']:.1f} ms, p95 {e2e['weight_push_ms_p95']:.1f} ms; "
        f"policy lag {e2e['policy_lag_mean']:.2f} versions; "
        + (f"Stable-Baselines3 SAC {sb3:.1f} steps/s (before and after the runs: "
           f"{' and '.join(f'{x:.1f}' for x in e2e['sb3_sac_steps_per_s_before_after'])}), offpolicy {e2e['vs_sb3']:.2f}× that "
           f"({e2e['vs_sb3_steady']:.2f}× over the middle half)" if sb3
           else "Stable-Baselines3: full runs only" if quick else "Stable-Baselines3 not installed")
        + (_rounds_line(e2e["rounds"]) if "rounds" in e2e else "")
    )


def _rounds_line(rounds: list[dict]) -> str:
    def each(key: str, form: str) -> str:
        return ", ".join(form.format(r[key]) for r in rounds)

    line = (f"; the median of {len(rounds)} rounds by the steady rate: steady updates/s "
            f"{each('updates_per_s_steady', '{:.1f}')}, steady vs the learner alone around it "
            f"{each('fraction_of_learner_only_around_steady', '{:.0%}')}")
    return line + (f", vs SB3 steady {each('vs_sb3_steady', '{:.2f}×')}" if rounds[0]["vs_sb3_steady"] else "")


def _median_run(runs: list[dict]) -> dict:
    """The run of median steady rate (the lower one of an even count), with every run's record
    under ``rounds`` when there are several."""
    middle = sorted(runs, key=lambda r: r["updates_per_s_steady"])[(len(runs) - 1) // 2]
    return {**middle, "rounds": [dict(r) for r in runs]} if len(runs) > 1 else middle


def bench_sb3(env_id: str, steps: int) -> float | None:
    """Stable-Baselines3 SAC updates/s at one update per step (same sizes), timed as the peers
    part times it; None when it is not installed."""
    return stable_baselines("sb3", env_id, steps).get("updates_per_s")



def part(args, report: Report) -> None:
    """Whole runs at UTD 1, in each set-up, beside Stable-Baselines3 (full runs); after the
    learner part, whose SAC rows they are measured against."""
    from pipeline.config import compose

    def rate(compiled: bool) -> float:
        key = ("sac", "offpolicy", compiled, 256, str(learner_device()))
        offpolicy = [r for r in report.records.get("learner", [])
                if (r["algo"], r["impl"], r["compiled"], r["batch_size"], r["device"]) == key]
        return offpolicy[0]["updates_per_s"] if offpolicy else float("nan")

    # the defaults, as compose chooses them for a run of this length (pipeline/machine.py)
    default_compile = compose([f"env={args.env}", f"total_frames={args.e2e_frames}", "init_random_frames=256"]).compile
    compile = default_compile if args.e2e_compile is None else args.e2e_compile
    if args.e2e_shapes:
        setups = {f"end_to_end_{workers}x{envs}": {"workers": workers, "envs_per_worker": envs, "compile": compile}
                  for workers, envs in args.e2e_shapes}
    else:
        setups = {"end_to_end": {"compile": compile}}
        if not args.quick:
            workers, envs = BATCHED_SHAPE
            setups["end_to_end_batched"] = {"workers": workers, "envs_per_worker": envs, "compile": False}
            setups["end_to_end_compiled"] = {"workers": workers, "envs_per_worker": envs, "compile": True}
    # Stable-Baselines3 right before the runs and after each round of them (full runs only):
    # their mean brackets the runs, as the learner alone does each run.
    sb3_runs = [] if args.quick else [bench_sb3(args.env, 2000)]
    rounds: dict[str, list[dict]] = {name: [] for name in setups}
    for _ in range(args.repeats):  # interleaved: a drift of the machine's speed hits every set-up
        for name, kwargs in setups.items():
            rounds[name].append(bench_end_to_end(args.env, args.e2e_frames, rate(kwargs["compile"]), **kwargs))
        if sb3_runs and sb3_runs[0] is not None:
            settle()
            sb3_runs.append(bench_sb3(args.env, 2000))
    if not sb3_runs or sb3_runs[0] is None:  # --quick, or Stable-Baselines3 not installed
        sb3_runs = []
    sb3 = statistics.mean(sb3_runs) if sb3_runs else None
    for name, runs in rounds.items():
        for e2e in runs:
            e2e["sb3_sac_steps_per_s"] = sb3
            e2e["sb3_sac_steps_per_s_before_after"] = sb3_runs or None
            e2e["vs_sb3"] = e2e["env_frames_per_s"] / sb3 if sb3 else None
            e2e["vs_sb3_steady"] = e2e["env_frames_per_s_steady"] / sb3 if sb3 else None
        e2e = _median_run(runs)
        report.add(_end_to_end_line(e2e, sb3, args.quick), **{name: e2e})
