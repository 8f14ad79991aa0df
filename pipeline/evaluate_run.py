"""``offpolicy eval RUN_DIR``: the latest checkpoint's actor, deterministic, on a fresh env."""

from __future__ import annotations

from pathlib import Path

from collectors.envs import inspect_env, make_env
from pipeline.builder import make_learner, make_loss, make_worker_policy
from pipeline.checkpoint import Checkpointer, UnsafeCheckpoint
from pipeline.config import compose
from pipeline.evaluation import evaluate


def evaluate_run(run_dir: Path, episodes: int | None = None, imports: tuple[str, ...] = ()) -> tuple[float, float, int, Path]:
    """Mean and std of the return over ``episodes``, their count, and the checkpoint evaluated
    (the newest that verifies; its buffer is not read). ``imports`` are the ``loss=`` and
    ``env=`` the caller vouches for, where the run's config names a module to import."""
    saved = run_dir / "config.yaml"
    if not run_dir.exists():
        raise FileNotFoundError(f"eval: {str(run_dir)!r} does not exist")
    if not saved.exists():
        raise FileNotFoundError(f"eval: {str(run_dir)!r} has no config.yaml")
    # Eval acts on the CPU, wherever and however the run trained: no compilation, no CUDA graphs.
    # The actor is built in this process: a run trained on Ray evaluates where Ray is absent.
    cfg = compose(["device=cpu", "compile=false", "cuda_graphs=false", "collector.backend=process", *imports], base=saved)
    try:
        checkpoint = Checkpointer(run_dir / "checkpoints").load_latest(with_buffer=False)
    except (FileNotFoundError, UnsafeCheckpoint) as err:
        raise FileNotFoundError(f"eval: {err}") from None
    info = inspect_env(cfg.env)
    learner = make_learner(cfg, make_loss(cfg, info))
    learner.load_state_dict(checkpoint.state["learner"])
    n = episodes or cfg.eval_episodes
    env = make_env(cfg.env, n)
    env.set_seed(cfg.seed + 20_000)
    mean, std = evaluate(make_worker_policy(cfg, info, learner), env, info.max_episode_steps or 1000)
    env.close()
    return mean, std, n, checkpoint.path
