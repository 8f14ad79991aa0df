"""The learner alone: a loss, its updates and its state, with no policy for any worker."""

from __future__ import annotations

import copy

import pytest
import torch
import torchrl.objectives

from losses import SACLoss, make_qvalue, make_tanh_normal_actor, make_value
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


def test_torchs_fused_adam_applies_a_gradient_of_another_layout_to_the_wrong_elements():
    """Where torch falls short, silently: the learner hands Adam each gradient in its parameter's
    layout (``pipeline.learner.in_layout_of``) because of this."""
    grad = (torch.arange(12.0) - 5.5).reshape(4, 3).t()  # shape (3, 4), strides (1, 3)
    steps = {}
    for fused in (False, True):
        param = torch.nn.Parameter(torch.zeros(3, 4))
        param.grad = grad
        torch.optim.Adam([param], lr=1.0, fused=fused).step()
        steps[fused] = param.detach().sign()
    assert torch.equal(steps[False], -grad.sign())
    assert not torch.equal(steps[True], steps[False])


@pytest.mark.parametrize("loss_class,v1", [(torchrl.objectives.SACLoss, False), (SACLoss, True), (SACLoss, False)],
                         ids=["torchrl", "offpolicy-v1", "offpolicy"])
def test_a_fused_learner_steps_as_plain_adam_whatever_layout_the_losss_gradients_have(loss_class, v1):
    """TorchRL's SACLoss, plugged in with ``loss=``, and SAC v1 return their critics' weight
    gradients transposed; they must train as they do under an unfused Adam, as SAC v2 does."""
    learners = []
    for fused in (False, True):
        torch.manual_seed(0)
        value = make_value(OBS, WIDTH) if v1 else None
        loss = build_loss(loss_class, make_tanh_normal_actor(OBS, box(), WIDTH), make_qvalue(OBS, ACT, WIDTH), value,
                          gamma=GAMMA, action_spec=box())
        learners.append(Learner(loss, lr=1e-2, tau=0.5, device=torch.device("cpu"), fused=fused))
    torch.manual_seed(1)
    batches = [make_batch(32) for _ in range(3)]
    for learner in learners:
        for i, batch in enumerate(batches):
            torch.manual_seed(10 + i)
            learner.update(batch.clone())
    plain, fused = (dict(learner.loss.named_parameters()) for learner in learners)
    for name, param in plain.items():
        torch.testing.assert_close(fused[name], param, atol=1e-5, rtol=1e-4, msg=name)
