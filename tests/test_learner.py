"""The learner alone: a loss, its updates and its state, with no policy for any worker."""

from __future__ import annotations

import copy

import torch

from losses import SACLoss, make_qvalue, make_tanh_normal_actor
from pipeline.learner import Learner, build_loss
from tests.test_losses import ACT, GAMMA, OBS, WIDTH, box, make_batch


def _learner() -> Learner:
    torch.manual_seed(0)
    loss = build_loss(SACLoss, make_tanh_normal_actor(OBS, box(), WIDTH), make_qvalue(OBS, ACT, WIDTH),
                      gamma=GAMMA, action_spec=box())
    return Learner(loss, lr=1e-2, tau=0.5, device=torch.device("cpu"))


def test_a_learner_trains_a_loss_with_no_worker_policy():
    learner = _learner()
    before = learner.loss.actor_network_params.data.clone()
    for _ in range(3):
        out = learner.update(make_batch(32))
    assert learner.updates == 3 and {"loss_actor", "loss_qvalue", "loss_alpha"} <= set(out.keys())
    assert not all(torch.equal(a, b) for a, b in zip(before.values(True, True),
                                                     learner.loss.actor_network_params.data.values(True, True)))
    # what the workers act with, and its version, are collectors.publication's
    assert not any(hasattr(learner, name) for name in ("publish", "worker_policy", "load_actor", "version"))
    state = copy.deepcopy(learner.state_dict())
    assert set(state) == {"loss", "optimizer", "updates", "actor_term_seen"}
    restored = _learner()
    restored.load_state_dict(state)
    assert restored.updates == 3
    for key, value in learner.loss.state_dict().items():
        torch.testing.assert_close(restored.loss.state_dict()[key], value)
