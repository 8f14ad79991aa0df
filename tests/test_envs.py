"""The envs a worker steps: what TorchRL's own wrapper and transforms would give, and MuJoCo envs
of one vector env share their model, never their state."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import Compose, DoubleToFloat, GymWrapper, RewardSum, TransformedEnv, default_info_dict_reader
from torchrl.envs.utils import ExplorationType, set_exploration_type

from collectors.envs import ReturnGymWrapper, WorkerSpec, make_env, share_mujoco_model
from collectors.mujoco_log import gym_make


@pytest.mark.parametrize("env_id, num_envs", [("Hopper-v5", 4), ("Pendulum-v1", 1)])
def test_an_env_steps_as_torchrls_wrapper_with_its_cast_and_return_transforms(env_id, num_envs):
    """``ReturnGymWrapper`` folds ``DoubleToFloat`` and ``RewardSum`` into its step: every key,
    dtype and value of a rollout, resets of single envs of the batch included, is TorchRL's."""
    if num_envs > 1:
        vector = gym.vector.SyncVectorEnv([lambda: gym_make(env_id)] * num_envs, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        reference = TransformedEnv(GymWrapper(vector), Compose(DoubleToFloat(), RewardSum()))
    else:
        reference = TransformedEnv(GymWrapper(gym_make(env_id)), Compose(DoubleToFloat(), RewardSum()))
    ours = make_env(env_id, num_envs)
    actions = torch.rand(300, *ours.action_spec.shape) * 2 - 1

    def rollout(env):
        env.set_seed(3)
        steps = iter(actions.clamp(ours.action_spec.space.low, ours.action_spec.space.high))
        return env.rollout(300, lambda td: td.set("action", next(steps)), break_when_any_done=False)

    expected, got = rollout(reference), rollout(ours)
    assert int(expected["next", "done"][:-1].sum()) > 0  # episodes ended and restarted inside the rollout
    assert set(got.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert got.get(key).dtype == expected.get(key).dtype, key
        assert torch.equal(got.get(key), expected.get(key)), key


def test_an_info_reader_and_a_frame_skip_still_work():
    """GymWrapper's info readers and frame skip, which the direct step does not read, take
    TorchRL's own step, with the cast and the running return on top."""
    env = make_env("HalfCheetah-v5")
    env.set_info_dict_reader(default_info_dict_reader(["x_position"]))
    rollout = env.rollout(5)
    assert rollout["next", "x_position"].shape == (5,)
    assert rollout["next", "observation"].dtype == torch.float32
    assert torch.allclose(rollout["next", "episode_reward"], rollout["next", "reward"].cumsum(0))

    skipping = ReturnGymWrapper(gym_make("Pendulum-v1"), frame_skip=3)
    rollout = skipping.rollout(2)
    assert skipping._env._elapsed_steps == 6  # the TimeLimit wrapper's count of gymnasium steps
    assert torch.allclose(rollout["next", "episode_reward"], rollout["next", "reward"].cumsum(0))


shares_models = pytest.mark.skipif(
    not hasattr(mujoco, "mj_copyData"), reason="MuJoCo before 3.5 binds no mj_copyData: each env keeps its own model"
)


def _trajectory(env: gym.Env, seed: int, actions: np.ndarray) -> np.ndarray:
    obs = [env.reset(seed=seed)[0]]
    obs += [env.step(action)[0] for action in actions]
    return np.stack(obs)


@shares_models
def test_envs_sharing_a_model_step_exactly_as_envs_with_their_own():
    actions = np.random.default_rng(0).uniform(-1, 1, (3, 60, 6)).astype(np.float32)
    shared = [gym_make("HalfCheetah-v5") for _ in range(3)]
    shared[2].unwrapped.data.qpos[0] = 0.5  # state an env set up before sharing is kept
    assert share_mujoco_model(shared) == 3
    assert shared[2].unwrapped.data.qpos[0] == 0.5
    assert len({id(env.unwrapped.model) for env in shared}) == 1
    assert len({id(env.unwrapped.data) for env in shared}) == 3
    # Interleaved steps: a state that leaked between the envs would show.
    trajectories = [[env.reset(seed=i)[0]] for i, env in enumerate(shared)]
    for t in range(actions.shape[1]):
        for i, env in enumerate(shared):
            trajectories[i].append(env.step(actions[i, t])[0])
    for i in range(3):
        alone = _trajectory(gym_make("HalfCheetah-v5"), i, actions[i])
        np.testing.assert_array_equal(np.stack(trajectories[i]), alone)


@shares_models
def test_a_model_that_differs_from_the_first_keeps_its_own():
    envs = [gym_make("HalfCheetah-v5") for _ in range(3)]
    envs[1].unwrapped.model.body_mass[1] *= 2
    heavy = envs[1].unwrapped.model
    assert share_mujoco_model(envs) == 2
    assert envs[1].unwrapped.model is heavy
    assert envs[2].unwrapped.model is envs[0].unwrapped.model


def test_mujoco_bindings_without_copy_data_leave_each_env_its_own_model(monkeypatch, tmp_path):
    """MuJoCo 2.3 to 3.4, which gymnasium[mujoco] accepts, bind no mj_copyData: a worker's envs
    then keep their own models and step, where sharing stopped the run with an AttributeError."""
    monkeypatch.delattr(mujoco, "mj_copyData", raising=False)
    envs = [gym_make("HalfCheetah-v5") for _ in range(3)]
    models = [env.unwrapped.model for env in envs]
    assert share_mujoco_model(envs) == 1
    assert all(env.unwrapped.model is model for env, model in zip(envs, models)), "each keeps the model it was built with"
    rollout = make_env("HalfCheetah-v5", 3, WorkerSpec(0, tmp_path)).rollout(5)
    assert rollout["next", "observation"].shape == (3, 5, 17)


def test_envs_without_a_mujoco_model_are_left_alone():
    envs = [gym_make("Pendulum-v1") for _ in range(2)]
    assert share_mujoco_model(envs) == 0


@shares_models
def test_a_worker_shares_its_model_unless_told_not_to(tmp_path):
    def models(share: bool) -> int:
        env = make_env("HalfCheetah-v5", 3, WorkerSpec(0, tmp_path, share_model=share))
        vector = env._env  # our ReturnGymWrapper → VectorEnvGuard → SyncVectorEnv
        return len({id(sim.unwrapped.model) for sim in vector.env.envs})

    assert models(True) == 1
    assert models(False) == 3


def test_mujoco_warnings_go_to_logging_not_to_a_log_file(tmp_path):
    """MuJoCo's own handler appends each warning to MUJOCO_LOG.TXT in the working directory and
    prints it: MuJoCo 4's deprecation of gymnasium's HalfCheetah XML did so for every env. That
    one is dropped; a real warning (an unstable simulation) is logged, with no file written."""
    code = (
        "import mujoco, numpy as np\n"
        "from collectors.envs import make_env\n"
        "from collectors.mujoco_log import gym_make\n"
        "make_env('HalfCheetah-v5', 2).rollout(3)\n"
        "sim = gym_make('Hopper-v5').unwrapped\n"
        "sim.data.qpos[0] = np.nan\n"
        "mujoco.mj_step(sim.model, sim.data)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "settotalmass" not in done.stdout + done.stderr
    assert "MuJoCo: Nan, Inf or huge value in QPOS" in done.stderr
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_a_mujoco_warning_handler_the_user_set_stays():
    def mine(message):
        pass

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(mine)
    try:
        gym_make("Hopper-v5").close()
        assert mujoco.get_mju_user_warning() is mine
    finally:
        mujoco.set_mju_user_warning(previous)


def test_an_evaluation_side_by_side_counts_each_envs_first_episode():
    """The episodes of an evaluation run side by side in one vector env: each return is that of
    the same episode run alone (Hopper's episodes end at different steps, and an env that ended
    is reset and stepped on), and no second episode is counted."""
    from collectors.exploration import exploration_policy
    from losses.networks import make_tanh_normal_actor
    from pipeline.evaluation import evaluate

    torch.manual_seed(0)
    env = make_env("Hopper-v5", 3)
    policy = exploration_policy(make_tanh_normal_actor(11, env.action_spec_unbatched, 32), env.action_spec_unbatched, True)
    result = evaluate(policy, env, 1000, seed=7)
    mean, std = result.mean, result.std
    alone = []
    for seed in (7, 8, 9):  # a vector env seeded s seeds its envs s, s + 1, ...
        single = make_env("Hopper-v5")
        single.set_seed(seed)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = single.rollout(1000, policy, break_when_any_done=True)
        alone.append(float(rollout.get(("next", "reward")).sum()))
        assert rollout.shape[-1] < 1000  # it ended early: the vector env stepped past its end
    assert mean == pytest.approx(float(np.mean(alone)), rel=1e-5)
    assert std == pytest.approx(float(np.std(alone)), rel=1e-4)
