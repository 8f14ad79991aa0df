"""``env_kwargs``: the env constructor's arguments reach every env a run makes (the workers', the
evaluation's, the trained policy's), and a bad one stops the run in one line before it starts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from collectors.envs import inspect_env, make_env
from helpers import FAST
from pipeline import evaluate, export_policy, load_policy, train
from pipeline.config import ConfigError

#: Hopper-v5 with its x position kept in the observation: 12 values instead of 11.
WITH_X = {"exclude_current_positions_from_observation": False}


def test_env_kwargs_reach_the_workers_the_evaluation_and_the_exported_policy(tmp_path):
    run_dir = tmp_path / "hopper"
    summary = train({**dict(o.split("=", 1) for o in FAST), "env": "Hopper-v5", "env_kwargs": WITH_X,
                     "preset": "none", "run_dir": str(run_dir), "total_frames": 1000, "eval_every": 100000})
    assert summary["exit_code"] == 0 and summary["frames"] >= 1000 and summary["updates"] > 300, summary
    policy = load_policy(run_dir)
    assert policy.observation_shape == (12,)
    # the evaluation env is made with them again: the run's own figure, to the digit
    again = evaluate(run_dir)
    assert again.mean == again.run_eval_return == summary["eval_return_mean"]
    # the workers' envs were too: their observations start with the torso's x position, which
    # the env's default leaves out (about 0 at a reset, where the next value, the torso's
    # height, is about 1.25), then grows as the hopper moves
    observations = np.asarray(np.memmap(run_dir / "buffer" / "observation.memmap", np.float32, "r").reshape(-1, 12))
    stored = observations[: summary["frames"]]
    first = stored[0]  # a worker's first frame: a reset
    assert abs(first[0]) < 0.01 and abs(first[1] - 1.25) < 0.01, first
    assert np.all(np.isfinite(stored)) and np.abs(stored[:, 0]).max() > 0.05
    sidecar = export_policy(run_dir, "pt2", tmp_path / "hopper.pt2")
    assert json.loads((tmp_path / "hopper.pt2.json").read_text()) == sidecar
    assert sidecar["env"] == "Hopper-v5" and sidecar["env_kwargs"] == WITH_X and sidecar["input"]["shape"] == ["batch", 12]
    # the stored transitions were made with them: a resume keeps them
    with pytest.raises(ConfigError, match="env_kwargs: the run's buffer holds transitions made with"):
        train([f"resume={run_dir}", "env_kwargs.exclude_current_positions_from_observation=true"])


@pytest.mark.parametrize(("env_kwargs", "culprit"), [
    ({"gravity": 9.8}, "env_kwargs.gravity: 'Pendulum-v1' takes no such argument (it takes: render_mode, g)"),
    ({"g": "strong"}, "env_kwargs: 'Pendulum-v1' made with {'g': 'strong'} does not step"),
    ({"render_mode": "human"}, "env_kwargs.render_mode: the videos choose it"),
])
def test_an_argument_the_env_cannot_take_is_one_line_before_the_run(tmp_path, env_kwargs, culprit):
    with pytest.raises(ConfigError) as caught:
        train({"env": "Pendulum-v1", "env_kwargs": env_kwargs, "run_dir": str(tmp_path / "r")})
    message = str(caught.value)
    assert message.startswith(culprit) and "\n" not in message, message
    assert not list(tmp_path.iterdir())


def test_max_episode_steps_is_gymnasium_make_s_and_the_step_limit_the_run_reads():
    info = inspect_env("Pendulum-v1", {"max_episode_steps": 50})
    assert info.max_episode_steps == 50  # the evaluation's episode length
    env = make_env("Pendulum-v1", env_kwargs={"max_episode_steps": 50})
    try:
        rollout = env.rollout(60, break_when_any_done=False)
    finally:
        env.close()
    assert rollout["next", "truncated"].squeeze(-1).nonzero().flatten().tolist() == [49]
