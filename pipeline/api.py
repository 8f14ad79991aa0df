"""The Python API: ``train``, ``evaluate``, ``load_policy`` and ``export_policy``, with the
configuration and the one-line errors of the command line, which is a shell over them.

    from pipeline import train, evaluate, load_policy

    if __name__ == "__main__":  # the workers are spawned: they import this script again
        summary = train({"env": "Pendulum-v1", "total_frames": 6000})   # or ["env=Pendulum-v1", ...]
        result = evaluate(summary["run_dir"])                           # the run's own last figure
        policy = load_policy(summary["run_dir"])
        action = policy(observation)                                    # numpy in, numpy out
"""

from __future__ import annotations

import json
import multiprocessing
from dataclasses import dataclass
from pathlib import Path

from collectors.envs import EnvError, Render, inspect_env, make_env
from pipeline.builder import make_worker_policy
from pipeline.config import ConfigError, compose
from pipeline.evaluation import EVAL_SEED
from pipeline.evaluation import evaluate as run_episodes
from pipeline.export import export_policy
from pipeline.policy import Policy, RunError, load_policy, load_run

__all__ = ["EvalResult", "Policy", "RunError", "evaluate", "export_policy", "load_policy", "train"]


def overrides_of(config: list[str] | dict | None) -> list[str]:
    """``key=value`` strings from a list of them, or from a dict of dotted keys or nested dicts
    (``{"algo.lr": 1e-3}`` or ``{"algo": {"lr": 1e-3}}``; ``{"algo": "td3"}`` picks the group's option)."""
    if config is None:
        return []
    if isinstance(config, dict):
        flat = []
        for key, value in config.items():
            if isinstance(value, dict):
                flat += [f"{key}.{inner}" for inner in overrides_of(value)]
            else:
                flat.append(f"{key}={json.dumps(value) if isinstance(value, (bool, type(None))) else value}")
        return flat
    if isinstance(config, str) or not all(isinstance(o, str) for o in config):
        raise ConfigError("overrides: a list of 'key=value' strings or a dict")
    return list(config)


def train(config: list[str] | dict | None = None) -> dict:
    """Train (or, with ``resume=RUN_DIR``, continue) one job, as ``offpolicy train`` does with
    the same overrides; returns its summary (``summary.json``'s content, NaN for null).

    Raises:
        ConfigError: a bad setting, env or run folder, in one line, before any worker starts.
    """
    from pipeline.training import train as train_run

    if getattr(multiprocessing.current_process(), "_inheriting", False):
        # A spawned worker runs the importing script's top level again before it starts: a
        # script that calls train() there would start a run in every worker.
        raise ConfigError("train: called while a worker process imports the script that calls it; "
                          "call it under `if __name__ == \"__main__\":`")
    overrides = overrides_of(config)
    resume = next((o.split("=", 1)[1] for o in overrides if o.startswith("resume=")), "")
    if resume:
        saved = Path(resume) / "config.yaml"
        if not Path(resume).is_dir():
            raise ConfigError(f"resume: {resume!r} does not exist" if not Path(resume).exists()
                              else f"resume: {resume!r} is not a run folder")
        if not saved.exists():
            raise ConfigError(f"resume: {resume!r} has no config.yaml")
        cfg = compose(overrides, base=saved)
    else:
        cfg = compose(overrides)
    try:
        inspect_env(cfg.env, cfg.env_kwargs)
    except EnvError as err:
        raise ConfigError(str(err)) from None
    return train_run(cfg)


@dataclass
class EvalResult:
    """An evaluation of a run's checkpoint: the returns, their mean, std and standard error,
    the evaluation seed and the figure the run itself recorded for that checkpoint (None: it did not evaluate it)."""

    returns: list[float]
    mean: float
    std: float
    stderr: float
    seed: int
    checkpoint: Path
    frames: int
    run_eval_return: float | None
    videos: list[Path]


def evaluate(run_dir: str | Path, episodes: int | None = None, seed: int | None = None,
             checkpoint: str | Path | None = None, imports: tuple[str, ...] = (),
             video: str | Path | None = None, video_episodes: int = 1, force: bool = False) -> EvalResult:
    """Deterministic episodes of ``run_dir``'s checkpoint (None: the newest that verifies).

    By default the run's own evaluation settings: its episode count and its evaluation seed, so
    the checkpoint a run evaluated last gives that evaluation's figure again; ``seed`` draws
    other episodes. ``video`` writes the first ``video_episodes`` episodes to that MP4 file
    (``name-2.mp4`` for the second, and so on), each with its return burned in.

    Raises:
        RunError: not a run folder, no usable checkpoint, an existing video file (unless
            ``force``), an env that cannot render here.
        ConfigError: a ``config.yaml`` that does not compose.
    """
    from pipeline.video import VideoError, check_renders, episode_videos, require_extra, write_mp4

    run = load_run(run_dir, checkpoint, imports)
    cfg, progress = run.cfg, run.checkpoint.state["progress"]
    n = episodes or cfg.eval_episodes
    paths = _video_paths(Path(video), min(video_episodes, n)) if video else []
    for path in paths:
        if path.exists() and not force:
            raise RunError(f"eval: {str(path)!r} exists (--force replaces it)")
    render = None
    if paths:
        try:
            require_extra("imageio", "imageio_ffmpeg", "PIL")
            check_renders(cfg.env, env_kwargs=cfg.env_kwargs)
        except VideoError as err:
            raise RunError(str(err)) from None
        render = Render()
    seed = cfg.seed + EVAL_SEED if seed is None else seed
    env = make_env(cfg.env, n, render=render, env_kwargs=cfg.env_kwargs)
    try:
        result = run_episodes(make_worker_policy(cfg, run.info, run.learner), env, run.info.max_episode_steps or 1000,
                              seed=seed, record=len(paths))
    finally:
        env.close()
    for path, frames in zip(paths, episode_videos(result)):
        write_mp4(path, frames, result.fps)
    frames = int(progress["frames"])
    same = progress.get("last_eval_frames") == frames and progress.get("eval_seed", -1) == seed and n == cfg.eval_episodes
    return EvalResult(result.returns, result.mean, result.std, result.stderr, seed, run.checkpoint.path, frames,
                      float(progress["eval_return_mean"]) if same else None, paths)


def _video_paths(video: Path, count: int) -> list[Path]:
    return [video if i == 0 else video.with_name(f"{video.stem}-{i + 1}{video.suffix}") for i in range(count)]
