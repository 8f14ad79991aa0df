"""``offpolicy bench --parts peers``: SAC at UTD 1 by the libraries a speed-minded user would
pick instead, then offpolicy with its defaults, one after the other on the same machine.

Each runs in its own subprocess (its own threads, imports and memory) with the same sizes: B=256,
256 × 256 actor and critics, one update per env step, learning from the 1,000th frame. Each is
timed after learning starts, as its loop allows:

- Stable-Baselines3 and SBX (``pip install 'offpolicy[bench,sbx]'``): a first ``learn`` warms up
  (random steps, the first updates, SBX's JIT compilation), a second one is timed.
- TorchRL's ``sota-implementations/sac/sac.py`` (the folder given by ``--sota-sac``, run from a
  copy with its own defaults: 8 envs in a ParallelEnv): it prints no rate, so it runs twice with
  different lengths, and the rate is the difference of their updates over the difference of
  their wall times (start-up and warm-up cancel). A first short run is discarded: the first
  start in a process tree pays one-off costs (cold imports, caches) the later ones do not.
- offpolicy: ``offpolicy train`` with the defaults and no evaluation, and without an env's preset
  (the peers train with the SAC paper's lr 3e-4 and learned α); the summary's steady updates/s
  (between its quarter marks).

A peer that is not installed, or not given, is skipped with its reason. A virtual machine's speed
drifts by a tenth or more within minutes, which one run after another reads as a ratio: with
``rounds`` > 1 every peer and offpolicy run once a round, offpolicy last in even rounds and first in odd
ones, and each ratio is the median of the rounds' own ratios.
"""

from __future__ import annotations

import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from omegaconf import OmegaConf

from pipeline.bench.measure import Report
from pipeline.versions import package_versions, versions_line

#: Random frames before the first update, for every peer.
LEARNING_STARTS = 1000

#: Run in a subprocess as ``python -c`` with the library, env id and step count as arguments:
#: a warm-up ``learn`` then a timed one; prints one JSON line.
_STABLE_BASELINES = """
import json, sys, time, warnings
warnings.filterwarnings("ignore")
library, env_id, steps, starts = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
if library == "sbx":
    import os
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
try:
    SAC = __import__("sbx" if library == "sbx" else "stable_baselines3", fromlist=["SAC"]).SAC
except ImportError as err:
    print(json.dumps({"skipped": f"not installed ({err.name}): pip install 'offpolicy[bench,sbx]'"}))
    sys.exit(0)
model = SAC("MlpPolicy", env_id, learning_starts=starts, batch_size=256, train_freq=1, gradient_steps=1,
            learning_rate=3e-4, policy_kwargs={"net_arch": [256, 256]}, seed=0, verbose=0,
            **({} if library == "sbx" else {"device": "cpu"}))
from stable_baselines3.common.logger import Logger  # SBX's too: its default leaves a folder in /tmp
model.set_logger(Logger(folder=None, output_formats=[]))
model.learn(starts + steps // 2)  # random frames, then updates (and SBX's compilation)
start = time.perf_counter()
model.learn(steps, reset_num_timesteps=False)
rate = steps / (time.perf_counter() - start)
from importlib.metadata import version
packages = ("sbx-rl", "jax", "flax") if library == "sbx" else ("stable-baselines3", "torch")
print(json.dumps({"updates_per_s": rate, "versions": {p: version(p) for p in packages}}))
"""


def stable_baselines(library: str, env_id: str, steps: int) -> dict:
    """Stable-Baselines3 (``sb3``) or SBX (``sbx``) SAC: updates/s after learning starts."""
    out = subprocess.run([sys.executable, "-c", _STABLE_BASELINES, library, env_id, str(steps), str(LEARNING_STARTS)],
                         capture_output=True, text=True, timeout=3600)
    if out.returncode:
        return {"skipped": f"failed (exit {out.returncode}): {_last_line(out.stderr)}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def torchrl_sota(folder: str | None, env_id: str, frames: int) -> dict:
    """TorchRL's sota SAC script: runs of ``frames`` and 2 × ``frames`` (in thousands, its batch),
    updates/s from their difference, after a discarded warm-up run."""
    if not folder:
        return {"skipped": "no --sota-sac folder given (pytorch/rl's sota-implementations/sac)"}
    if not (Path(folder) / "sac.py").is_file():
        return {"skipped": f"--sota-sac {folder!r} has no sac.py"}
    short = max(1000, round(frames / 1000) * 1000) + LEARNING_STARTS
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "sac"
        shutil.copytree(folder, copy)
        for run, total in enumerate((short, short, 2 * short - LEARNING_STARTS)):
            start = time.perf_counter()
            out = subprocess.run(
                [sys.executable, "sac.py", f"env.name={env_id}", f"collector.total_frames={total}",
                 f"collector.init_random_frames={LEARNING_STARTS}", "logger.backend=", "logger.eval_iter=1000000000"],
                cwd=copy, capture_output=True, text=True, timeout=3600,
            )
            if out.returncode:
                return {"skipped": f"sac.py failed (exit {out.returncode}): {_last_line(out.stderr)}"}
            if run:  # every batch trains, from the one that reaches init_random_frames: one update a frame
                runs[total] = time.perf_counter() - start
    (u1, t1), (u2, t2) = sorted(runs.items())
    if t2 <= t1:
        return {"skipped": f"sac.py's {u2}-frame run took no longer than its {u1}-frame run ({t2:.1f} s, {t1:.1f} s): "
                           "the machine's speed changed between them"}
    return {"updates_per_s": (u2 - u1) / (t2 - t1), "runs": {str(u): t for u, t in runs.items()},
            "versions": package_versions("torchrl", "torch")}


def offpolicy(env_id: str, frames: int, overrides: tuple[str, ...] = ()) -> dict:
    """``offpolicy train`` with the defaults (no evaluation): steady updates/s, and the shape the
    defaults chose."""
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        out = subprocess.run(
            [sys.executable, "-m", "pipeline", "train", f"env={env_id}", f"total_frames={frames}",
             f"init_random_frames={LEARNING_STARTS}", f"eval_every={10 * frames}", f"checkpoint_every={10 * frames}",
             f"run_dir={run_dir}", "logger.progress=false", "preset=none", *overrides],
            capture_output=True, text=True, timeout=3600,
        )
        if out.returncode:
            return {"skipped": f"offpolicy train failed (exit {out.returncode}): {_last_line(out.stderr)}"}
        summary = json.loads((run_dir / "summary.json").read_text())
        saved = OmegaConf.load(run_dir / "config.yaml")
    keys = ("updates_per_s_learning", "learner_threads_used", "policy_lag_mean")
    return {"updates_per_s": summary["updates_per_s_steady"], **{k: summary[k] for k in keys},
            "workers": saved.collector.workers, "envs_per_worker": saved.collector.envs_per_worker, "compile": saved.compile,
            "versions": package_versions("offpolicy", "torch", "torchrl")}


def _last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1][:300] if lines else "no output"


#: The peers, as the table names them.
NAMES = {"sbx": "SBX (JAX)", "sb3": "Stable-Baselines3", "torchrl_sota": "TorchRL sota-implementations/sac/sac.py"}


def bench_peers(env_id: str, steps: int, frames: int, sota_folder: str | None, rounds: int = 1) -> dict:
    """Every peer and offpolicy, ``rounds`` times; the ratios of offpolicy to each."""
    runs = {
        "sb3": lambda: stable_baselines("sb3", env_id, steps),
        "sbx": lambda: stable_baselines("sbx", env_id, steps),
        "torchrl_sota": lambda: torchrl_sota(sota_folder, env_id, steps),
        "offpolicy": lambda: offpolicy(env_id, frames),
    }
    order = list(runs)
    measured = []
    for r in range(rounds):
        names = order if r % 2 == 0 else order[-1:] + order[:-1]  # offpolicy first in odd rounds
        measured.append({name: runs[name]() for name in names})
    return combine_rounds(env_id, measured)


def combine_rounds(env_id: str, measured: list[dict]) -> dict:
    """One report from the rounds: each row the median of its rates, each ratio the median of the
    rounds' own ratios (a peer skipped in a round leaves that round out)."""
    report = {"env": env_id, "rounds": len(measured)}
    for name in ("offpolicy", *NAMES):
        rows = [m[name] for m in measured]
        timed = [row for row in rows if "updates_per_s" in row]
        if not timed:
            report[name] = rows[0]
            continue
        report[name] = {**timed[0], "updates_per_s": statistics.median(r["updates_per_s"] for r in timed)}
        if len(measured) > 1:
            report[name]["rounds_updates_per_s"] = [row.get("updates_per_s") for row in rows]
    for peer in NAMES:
        ratios = [m["offpolicy"]["updates_per_s"] / m[peer]["updates_per_s"] for m in measured
                  if m["offpolicy"].get("updates_per_s") and m[peer].get("updates_per_s")]
        report[peer]["offpolicy_over_it"] = statistics.median(ratios) if ratios else None
        if len(measured) > 1:
            report[peer]["rounds_offpolicy_over_it"] = ratios
    return report


def markdown(report: dict) -> str:
    rounds = report.get("rounds", 1)
    how = "one after the other" if rounds == 1 else f"{rounds} rounds, medians (each round's in brackets)"
    rows = [f"SAC on {report['env']} at UTD 1, B=256, 256 × 256, updates/s after learning starts, {how}:",
            "", "| | updates/s | offpolicy ÷ it |", "|---|---|---|"]
    offpolicy_row = report["offpolicy"]
    shape = (f" ({offpolicy_row['workers']} × {offpolicy_row['envs_per_worker']} envs, compile={str(offpolicy_row['compile']).lower()})"
             if "workers" in offpolicy_row else "")
    rows.append(f"| offpolicy, defaults{shape} | {_rate(offpolicy_row)} | – |")
    for peer, name in NAMES.items():
        r = report[peer]
        ratio = f"{r['offpolicy_over_it']:.2f}×" if r.get("offpolicy_over_it") else "–"
        if r.get("rounds_offpolicy_over_it"):
            ratio += " (" + ", ".join(f"{x:.2f}" for x in r["rounds_offpolicy_over_it"]) + ")"
        rows.append(f"| {name} | {_rate(r)} | {ratio} |")
    versions = [f"{name}: " + versions_line(report[key]["versions"])
                for key, name in (("offpolicy", "offpolicy"), *NAMES.items()) if report[key].get("versions")]
    return "\n".join(rows + (["", "Versions: " + "; ".join(versions)] if versions else []))


def _rate(row: dict) -> str:
    if "updates_per_s" not in row:
        return f"skipped: {row['skipped']}"
    each = row.get("rounds_updates_per_s")
    return f"{row['updates_per_s']:.1f}" + (" (" + ", ".join("–" if x is None else f"{x:.1f}" for x in each) + ")" if each else "")


def part(args, report: Report) -> None:
    """Stable-Baselines3, SBX, TorchRL's sota script and offpolicy, one after the other, in rounds."""
    peers = bench_peers(args.env, args.peer_steps, args.peer_frames, args.sota_sac, args.peer_rounds)
    report.add(markdown(peers), peers=peers)
