"""Environment factories: TorchRL ``GymEnv`` (a gymnasium vector env when batched), float32."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import gymnasium as gym
from torchrl.data import Bounded
from torchrl.envs import Compose, DoubleToFloat, EnvBase, GymEnv, GymWrapper, InitTracker, RewardSum, TransformedEnv


class EnvError(ValueError):
    """An env id this pipeline cannot train on, reported in one line before any worker starts."""


@dataclass(frozen=True)
class EnvInfo:
    """What the learner needs to size its networks, read once from a probe env."""

    env_id: str
    obs_dim: int
    action_spec: Bounded
    max_episode_steps: int | None


def make_env(env_id: str, num_envs: int = 1) -> EnvBase:
    """One TorchRL env; ``num_envs`` > 1 steps a gymnasium sync vector env of that size inside it.

    MuJoCo observations are float64: ``DoubleToFloat`` casts them for the float32 networks.
    ``InitTracker`` marks episode starts, where Ornstein-Uhlenbeck noise resets; ``RewardSum``
    carries the running return, so the learner reads training returns off the buffer.
    """
    if num_envs > 1:
        # In-process stepping: TorchRL's GymEnv(num_envs=...) would start an AsyncVectorEnv, a
        # subprocess per env inside each worker.
        vec = gym.vector.SyncVectorEnv(
            [partial(gym.make, env_id)] * num_envs, autoreset_mode=gym.vector.AutoresetMode.DISABLED
        )
        env = GymWrapper(vec)
    else:
        env = GymEnv(env_id)
    return TransformedEnv(env, Compose(DoubleToFloat(), InitTracker(), RewardSum()))


def env_factory(env_id: str, num_envs: int = 1):
    """A picklable constructor for the worker processes."""
    return partial(make_env, env_id, num_envs)


def inspect_env(env_id: str) -> EnvInfo:
    """Check that ``env_id`` exists and has a flat Box observation and a Box action space."""
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as err:
        raise EnvError(f"env: unknown gymnasium id {env_id!r} ({str(err).splitlines()[0]})") from None
    probe = gym.make(env_id)
    try:
        obs_space, act_space = probe.observation_space, probe.action_space
    finally:
        probe.close()
    if not isinstance(act_space, gym.spaces.Box):
        raise EnvError(
            f"env: {env_id!r} has a {type(act_space).__name__} action space; accepted: Box (continuous)"
        )
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise EnvError(f"env: {env_id!r} has observation space {obs_space}; accepted: a flat Box")
    env = make_env(env_id)
    try:
        action_spec = env.action_spec
    finally:
        env.close()
    return EnvInfo(env_id, int(obs_space.shape[0]), action_spec, spec.max_episode_steps)
