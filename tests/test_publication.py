"""What the workers act with: the learner's actor weights, copied to a CPU policy and versioned."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from collectors.envs import inspect_env
from collectors.exploration import VERSION_KEY, exploration_policy
from collectors.publication import WeightPublisher, policy_lag
from losses import TD3Loss, make_deterministic_actor, make_qvalue
from pipeline.builder import make_learner, make_loss, make_worker_policy
from pipeline.config import ConfigError, compose
from pipeline.learner import Learner, build_loss
from pipeline.periodic import restore_learner
from tests.test_losses import ACT, GAMMA, OBS, WIDTH, box, make_batch


def _td3() -> Learner:
    torch.manual_seed(0)
    loss = build_loss(TD3Loss, make_deterministic_actor(OBS, box(), WIDTH), make_qvalue(OBS, ACT, WIDTH),
                      gamma=GAMMA, action_spec=box())
    return Learner(loss, lr=1e-2, tau=0.5, device=torch.device("cpu"))


def _same(module: torch.nn.Module, params: TensorDict) -> bool:
    actor = TensorDict.from_module(module).data
    return all(torch.equal(actor.get(key), params.data.get(key)) for key in params.keys(True, True))


@pytest.mark.parametrize("ou_noise", [False, True])  # our one module, and TorchRL's composite
def test_each_publication_copies_the_weights_under_the_next_version(ou_noise):
    learner = _td3()
    params = learner.loss.actor_network_params
    policy = exploration_policy(copy.deepcopy(learner.loss.actor_network), box(), stochastic=False, ou_noise=ou_noise)
    publisher = WeightPublisher(params, policy)
    learner.update(make_batch(32))
    assert publisher.version == 0 and not _same(policy.module[0], params), "the workers' weights move only when published"
    weights = publisher.publish()
    assert publisher.version == 1 and _same(policy.module[0], params)
    assert all(t.device.type == "cpu" for t in weights.values(True, True))
    frames = policy(TensorDict(observation=torch.randn(5, OBS), batch_size=[5]))
    assert frames[VERSION_KEY].tolist() == [1] * 5
    assert policy_lag(frames, 3) == 2.0
    with torch.no_grad():
        next(iter(params.values(True, True))).add_(1.0)
    assert not _same(policy.module[0], params), "the workers' copy shares no memory with the live weights"


def test_the_version_is_restored_from_where_checkpoints_keep_it():
    trained = _td3()
    trained.update(make_batch(32))
    saved = {**copy.deepcopy(trained.state_dict()), "version": 7}  # the checkpoint's learner entry, as ever
    learner = _td3()
    publisher = WeightPublisher(learner.loss.actor_network_params,
                                exploration_policy(copy.deepcopy(learner.loss.actor_network), box(), stochastic=False))
    restore_learner(saved, learner, publisher)
    assert (learner.updates, publisher.version) == (1, 7)
    publisher.publish()
    assert publisher.version == 8 and _same(publisher.policy.module[0], trained.loss.actor_network_params)
    with pytest.raises(ConfigError, match="^checkpoint: its learner state is not of the form offpolicy writes$"):
        restore_learner({**saved, "version": "7"}, learner, publisher)


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg"])
def test_the_built_worker_policy_holds_the_learners_weights(algo):
    """``offpolicy eval`` acts with ``make_worker_policy`` of a restored learner, unpublished."""
    cfg = compose([f"algo={algo}", "env=Pendulum-v1"])
    info = inspect_env(cfg.env)
    trained = make_learner(cfg, make_loss(cfg, info))
    for _ in range(2):
        trained.update(make_batch(32, obs_dim=info.obs_dim, act_dim=1, spec=info.action_spec))
    learner = make_learner(cfg, make_loss(cfg, info))
    learner.load_state_dict(copy.deepcopy(trained.state_dict()))
    policy = make_worker_policy(cfg, info, learner)
    assert _same(policy.module[0], trained.loss.actor_network_params)
