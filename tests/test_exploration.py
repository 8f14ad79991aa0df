"""The workers' exploration policy: one module over plain tensors, acting as TorchRL's composite."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule

from collectors.exploration import VERSION_KEY, ExplorationPolicy, exploration_policy
from losses import make_deterministic_actor, make_tanh_normal_actor

OBS, ACT, N = 4, 3, 20_000
SPEC = Bounded(torch.tensor([-2.0, 0.0, -1.0]), torch.tensor([1.0, 3.0, 1.0]), shape=(ACT,))


def _obs(n: int = N) -> TensorDict:
    torch.manual_seed(0)
    return TensorDict(observation=torch.randn(1, OBS).expand(n, OBS).clone(), batch_size=[n])


def test_sac_samples_the_actors_tanh_normal():
    actor = make_tanh_normal_actor(OBS, SPEC, 32)
    policy = exploration_policy(actor, SPEC, stochastic=True)
    assert isinstance(policy, ExplorationPolicy) and policy.module[0] is actor
    # a weight push carries each actor weight once, plus the version tag and the bounds
    pushed = list(TensorDict.from_module(policy).keys(True, True))
    assert len(pushed) == len(list(TensorDict.from_module(actor).keys(True, True))) + 4
    with set_exploration_type(ExplorationType.RANDOM):
        ours = policy(_obs())["action"]
        torch.manual_seed(1)
        theirs = actor(_obs())["action"]
    assert ((ours >= SPEC.space.low) & (ours <= SPEC.space.high)).all()
    torch.testing.assert_close(ours.mean(0), theirs.mean(0), atol=0.03, rtol=0)
    torch.testing.assert_close(ours.std(0), theirs.std(0), atol=0.03, rtol=0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(policy(_obs(2))["action"], actor(_obs(2))["action"])


@pytest.mark.parametrize("noise", [0.1, 0.5])
def test_deterministic_actor_gets_clipped_gaussian_noise_like_torchrl(noise):
    actor = make_deterministic_actor(OBS, SPEC, 32)
    policy = exploration_policy(actor, SPEC, stochastic=False, noise=noise)
    assert isinstance(policy, ExplorationPolicy)
    half_range = (SPEC.space.high - SPEC.space.low) / 2
    theirs_module = AdditiveGaussianModule(spec=SPEC, sigma_init=1.0, sigma_end=1.0, std=noise * half_range, safe=True)
    with set_exploration_type(ExplorationType.RANDOM):
        ours = policy(_obs())["action"]
        theirs = theirs_module(actor(_obs()))["action"]
    assert ((ours >= SPEC.space.low) & (ours <= SPEC.space.high)).all()
    torch.testing.assert_close(ours.mean(0), theirs.mean(0), atol=0.03, rtol=0)
    torch.testing.assert_close(ours.std(0), theirs.std(0), atol=0.03, rtol=0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(policy(_obs(2))["action"], actor(_obs(2))["action"])


def test_every_frame_carries_the_version_and_ou_noise_keeps_torchrl_s_module():
    policy = exploration_policy(make_deterministic_actor(OBS, SPEC, 32), SPEC, stochastic=False)
    policy.module[1].version.fill_(7)
    out = policy(_obs(5))
    assert out[VERSION_KEY].tolist() == [7] * 5 and set(out.keys()) == {"observation", "action", VERSION_KEY}
    ou = exploration_policy(make_deterministic_actor(OBS, SPEC, 32), SPEC, stochastic=False, ou_noise=True)
    assert not isinstance(ou, ExplorationPolicy)


def test_envs_write_episode_starts_only_for_a_policy_that_reads_them():
    """OU noise resets where "is_init" is set (TorchRL's module only warns when it is missing);
    the other policies' envs skip ``InitTracker``."""
    import warnings

    import gymnasium as gym

    from collectors.envs import make_env, reads_episode_starts

    space = gym.make("Pendulum-v1").action_space
    spec = Bounded(torch.as_tensor(space.low), torch.as_tensor(space.high), shape=space.shape)
    actor = make_deterministic_actor(3, spec, 32)
    ou = exploration_policy(actor, spec, stochastic=False, ou_noise=True)
    gaussian = exploration_policy(actor, spec, stochastic=False)
    sac = exploration_policy(make_tanh_normal_actor(3, spec, 32), spec, stochastic=True)
    assert reads_episode_starts(ou) and not reads_episode_starts(gaussian) and not reads_episode_starts(sac)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        rollout = make_env("Pendulum-v1", episode_starts=reads_episode_starts(ou)).rollout(3, ou)
    assert not [w for w in record if "is_init" in str(w.message)]
    assert rollout["is_init"][:, 0].tolist() == [True, False, False]
    assert "is_init" not in make_env("Pendulum-v1", episode_starts=reads_episode_starts(sac)).reset().keys()
