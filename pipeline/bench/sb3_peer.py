"""``offpolicy learning --peer sb3``: a grid's SAC runs by Stable-Baselines3, on the same env
version, seeds and settings as offpolicy's run of the same (env, seed) (its preset and the grid's
overrides included), evaluated as offpolicy evaluates (deterministic episodes every
``eval_every`` frames, side by side, from the same seeds each time). Each run writes the files
an offpolicy run's folder holds for the grid (``summary.json``, ``eval_curve.json``), so that
``--compare`` lays the two grids side by side, over frames and over minutes.

A run goes in its own interpreter (``python -m pipeline.bench.sb3_peer RUN_DIR``, its settings
in ``RUN_DIR/peer.json``): SB3's torch threads are its own. It does not resume: SB3 saves its
replay buffer by pickling, which offpolicy never reads back; an interrupted run starts again.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from pipeline.versions import package_versions

#: the file a peer run reads its settings from
SPEC = "peer.json"
#: the bounds SB3's SAC actor clamps log σ to, whatever offpolicy's actor does
SB3_LOG_SIGMA_BOUNDS = (-20.0, 2.0)


class PeerError(Exception):
    """A setting SB3's SAC has no counterpart for, or SB3 that is not installed."""


def algos() -> list[str]:
    """The algorithms SB3's SAC is the counterpart of."""
    from pipeline.algos import ALGORITHMS
    from pipeline.algos.sac import SAC

    return [name for name, algorithm in ALGORITHMS.items() if type(algorithm) is SAC and algorithm.benchmarked]


def spec(cfg) -> dict:
    """SB3's SAC arguments for offpolicy's config ``cfg``, or PeerError naming what has none."""
    a = cfg.algo
    if a.name not in algos():  # SAC v2; v1's value network has no counterpart there
        raise PeerError(f"--peer sb3 runs SAC only (got algo={a.name})")
    unmatched = {"replay.n_step": cfg.replay.n_step != 1, "replay.prioritized": cfg.replay.prioritized,
                 "loss": bool(cfg.loss), "algo.loss_function": a.loss_function != "l2",
                 "algo.log_sigma_bounds": a.log_sigma_bounds not in (None, list(SB3_LOG_SIGMA_BOUNDS))}
    for key, differs in unmatched.items():
        if differs:
            raise PeerError(f"--peer sb3: {key} has no counterpart in SB3's SAC")
    if cfg.utd_ratio != round(cfg.utd_ratio) or cfg.utd_ratio < 1:
        raise PeerError(f"--peer sb3: utd_ratio={cfg.utd_ratio} is not a whole number of gradient steps a frame")
    return {
        "env": cfg.env, **({"env_kwargs": dict(cfg.env_kwargs)} if cfg.env_kwargs else {}),
        "seed": cfg.seed, "frames": cfg.total_frames,
        "eval_every": cfg.eval_every, "eval_episodes": cfg.eval_episodes,
        "sac": {
            "learning_rate": a.lr, "buffer_size": min(cfg.replay.capacity, cfg.total_frames),
            "learning_starts": max(cfg.init_random_frames, a.batch_size), "batch_size": a.batch_size,
            "tau": a.tau, "gamma": a.gamma, "train_freq": 1, "gradient_steps": int(cfg.utd_ratio),
            "ent_coef": a.alpha_init if a.fixed_alpha else f"auto_{a.alpha_init}",
            "target_entropy": "auto" if a.target_entropy is None else a.target_entropy,
            "policy_kwargs": {"net_arch": [a.width] * a.depth, "n_critics": a.num_qvalue_nets},
            "seed": cfg.seed,
        },
    }


def run(run_dir: Path, settings: dict) -> int:
    """One peer run in its own interpreter, which dies with this one; its exit code (130 when
    Ctrl-C stopped it, 143 for SIGTERM, 129 for SIGHUP, as an offpolicy run's). The signals
    are taken explicitly: a command started in the background by a shell ignores SIGINT."""
    from pipeline.signals import StopSignals, Terminated

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / SPEC).write_text(json.dumps(settings, indent=2))
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    child = subprocess.Popen([sys.executable, "-m", "pipeline.bench.sb3_peer", str(run_dir), str(os.getpid())], env=env)
    stop = StopSignals()
    try:
        with stop:
            return child.wait()
    except (KeyboardInterrupt, Terminated):
        return stop.code
    finally:
        if child.poll() is None:
            child.terminate()
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()


def same_settings(run_dir: Path, settings: dict) -> bool:
    """Whether a run folder's peer run was made with ``settings`` (a folder without one: yes)."""
    try:
        return json.loads((run_dir / SPEC).read_text()) == settings
    except FileNotFoundError:
        return True
    except (OSError, ValueError):
        return False


def _evaluate(model, env_id: str, env_kwargs: dict, episodes: int, seed: int) -> float:
    """The mean return of ``episodes`` deterministic episodes, side by side, env i seeded seed + i."""
    import gymnasium as gym
    import numpy as np

    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id, **env_kwargs) for _ in range(episodes)])
    obs, _ = envs.reset(seed=seed)
    returns, running = np.zeros(episodes), np.ones(episodes, dtype=bool)
    while running.any():
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = envs.step(action)
        returns += reward * running
        running &= ~(terminated | truncated)
    envs.close()
    return float(returns.mean())


def _main(run_dir: Path, parent: int) -> int:
    from collectors.guard import die_with_parent

    die_with_parent(parent)
    settings = json.loads((run_dir / SPEC).read_text())
    try:
        from stable_baselines3 import SAC
        from stable_baselines3.common.logger import Logger
    except ImportError as err:
        print(f"offpolicy learning: error: --peer sb3 needs Stable-Baselines3 ({err.name}): "
              "pip install 'offpolicy[bench]'", file=sys.stderr)
        return 2
    import gymnasium as gym

    env_kwargs = settings.get("env_kwargs", {})
    model = SAC("MlpPolicy", gym.make(settings["env"], **env_kwargs), verbose=0, device="cpu", **settings["sac"])
    model.set_logger(Logger(folder=None, output_formats=[]))  # its default leaves a folder in /tmp
    eval_seed = settings["seed"] + 10_000  # apart from the training env's seed, as offpolicy's evaluation
    curve, start, frames = [], time.perf_counter(), 0
    while frames < settings["frames"]:
        steps = min(settings["eval_every"], settings["frames"] - frames)
        model.learn(steps, reset_num_timesteps=frames == 0)
        frames += steps
        curve.append((frames, _evaluate(model, settings["env"], env_kwargs, settings["eval_episodes"], eval_seed),
                      time.perf_counter() - start))
        (run_dir / "eval_curve.json").write_text(json.dumps(curve))
    wall = time.perf_counter() - start
    summary = {"exit_code": 0, "frames": frames, "updates": int(model._n_updates), "eval_return_mean": curve[-1][1],
               "wall_time_s": wall, "env_frames_per_s": frames / wall, "library": "stable-baselines3",
               "versions": package_versions("stable-baselines3", "torch", "gymnasium", "mujoco")}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(_main(Path(sys.argv[1]), int(sys.argv[2])))
    except KeyboardInterrupt:
        sys.exit(130)
