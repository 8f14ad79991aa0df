"""Tests of the DDPG / TD3 / SAC losses: equivalence with TorchRL, gradient routing, the batch
contract, the tanh-normal log-probability, temperature, target updates and the TD target."""

from __future__ import annotations

import copy
import math
import re

import pytest
import torch
import torchrl.objectives as trl
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhModule, TanhNormal, ValueOperator
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives import SoftUpdate, ValueEstimators

from losses import (
    BatchError,
    DDPGLoss,
    SACLoss,
    TD3Loss,
    make_deterministic_actor,
    make_qvalue,
    make_tanh_normal_actor,
    make_value,
    mlp,
)
from losses.sac import tanh_normal_rsample
from pipeline.algos import ALGORITHMS
from pipeline.learner import ForeachSoftUpdate, has_targets

OBS, ACT, WIDTH = 3, 2, 32
GAMMA = 0.9  # not TorchRL's default 0.99, so a gamma that is not passed through shows up


def box(dim: int = ACT, asymmetric: bool = False) -> Bounded:
    if asymmetric:
        low = torch.tensor([-2.0, 0.0, -1.0, -0.5, -3.0, 1.0])[:dim]
        high = torch.tensor([1.0, 3.0, 1.0, 0.5, -1.0, 4.0])[:dim]
        return Bounded(low, high, shape=(dim,))
    return Bounded(-torch.ones(dim), torch.ones(dim), shape=(dim,))


def make_batch(
    batch_size: int,
    obs_dim: int = OBS,
    act_dim: int = ACT,
    spec: Bounded | None = None,
    terminated: torch.Tensor | None = None,
    truncated: torch.Tensor | None = None,
) -> TensorDict:
    """A random transition batch with the keys of the plug-in contract (done = terminated | truncated)."""
    spec = box(act_dim) if spec is None else spec
    low, high = spec.space.low, spec.space.high
    if terminated is None:
        terminated = torch.rand(batch_size, 1) < 0.2
    if truncated is None:
        truncated = torch.rand(batch_size, 1) < 0.1
    return TensorDict(
        {
            "observation": torch.randn(batch_size, obs_dim),
            "action": low + (high - low) * torch.rand(batch_size, act_dim),
            "next": {
                "observation": torch.randn(batch_size, obs_dim),
                "reward": torch.randn(batch_size, 1),
                "done": terminated | truncated,
                "terminated": terminated,
            },
        },
        batch_size=[batch_size],
    )


@torch.no_grad()
def copy_params(dst, src) -> None:
    """dst ← src, key by key; the two must hold exactly the same keys and shapes."""
    src_keys = set(src.keys(True, True))
    assert set(dst.keys(True, True)) == src_keys
    for key in src_keys:
        dst.get(key).copy_(src.get(key))


@torch.no_grad()
def perturb(loss, name: str, scale: float = 0.1) -> None:
    """Move ``target_<name>`` away from ``<name>``; buffers (e.g. action bounds) stay as they are."""
    online, target = getattr(loss, name), getattr(loss, "target_" + name)
    for key in online.keys(True, True):
        if online.get(key).requires_grad:
            target.get(key).add_(scale * torch.randn_like(target.get(key)))
    assert_differs(target, online)


def assert_differs(a, b) -> None:
    assert any(not torch.equal(a.get(k), b.get(k)) for k in a.keys(True, True))


def copy_all(dst, src, names) -> None:
    for name in names:
        copy_params(getattr(dst, name), getattr(src, name))


TD3_PARAMS = (
    "actor_network_params",
    "target_actor_network_params",
    "qvalue_network_params",
    "target_qvalue_network_params",
)


def with_updater(loss):
    """TorchRL warns about target networks without an updater: give every loss one.

    The updater copies online → target when built, so build it before moving any target.
    """
    SoftUpdate(loss, tau=0.005)
    return loss


_GROUP = {
    "actor_network_params": "actor",
    "qvalue_network_params": "qvalue",
    "value_network_params": "value",
    "log_alpha": "log_alpha",
}


def grad_groups(loss, term: torch.Tensor) -> set[str]:
    """The parameter groups that receive a non-None, nonzero gradient from ``term`` alone."""
    named = list(loss.named_parameters())
    assert {_GROUP[n.split(".")[0]] for n, _ in named}  # every parameter belongs to a known group
    if not term.requires_grad:
        return set()
    grads = torch.autograd.grad(term, [p for _, p in named], allow_unused=True, retain_graph=True)
    return {
        _GROUP[n.split(".")[0]] for (n, _), g in zip(named, grads) if g is not None and g.abs().sum() > 0
    }


def rel_close(ours: float, theirs: float, rtol: float = 0.02, atol: float = 0.0) -> bool:
    return abs(ours - theirs) <= rtol * abs(theirs) + atol


# --------------------------------------------------------------------------------------------
# 1. The matmul path equals TorchRL's code, draw for draw, on the same weights and batch
# --------------------------------------------------------------------------------------------

TORCHRL = {"sac": trl.SACLoss, "td3": trl.TD3Loss, "ddpg": trl.DDPGLoss}


def _nets(kind: str, spec: Bounded, obs_key: str = "observation", action_key: str = "action", critic=None):
    """The builders' networks, reading ``obs_key`` and writing (reading) ``action_key``."""
    if kind == "sac":
        net = make_tanh_normal_actor(OBS, spec, WIDTH).module[0].module
        actor = ProbabilisticActor(
            TensorDictModule(net, in_keys=[obs_key], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"],
            out_keys=[action_key],
            spec=spec,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        )
    else:
        actor = Actor(make_deterministic_actor(OBS, spec, WIDTH).module, in_keys=[obs_key], out_keys=[action_key], spec=spec)
    q = critic() if critic is not None else make_qvalue(OBS, ACT, WIDTH)
    q = ValueOperator(q.module, in_keys=[obs_key, action_key], out_keys=["state_action_value"])
    return actor, q


def _loss_pair(kind: str, spec: Bounded, ctor: dict, keys: dict | None = None, critic=None):
    """Ours and TorchRL's, built with the same TorchRL arguments, TorchRL's holding our
    state_dict (a strict load: the names agree), the target networks moved off the online ones."""
    keys = keys or {}
    actor, q = _nets(kind, spec, keys.get("observation", "observation"), keys.get("action", "action"), critic)
    extra = {"action_spec": spec} if kind != "ddpg" else {}
    ours = LOSSES[kind](copy.deepcopy(actor), copy.deepcopy(q), **extra, **ctor)
    theirs = TORCHRL[kind](copy.deepcopy(actor), copy.deepcopy(q), **extra, **ctor)
    for loss in (ours, theirs):
        if has_targets(loss):
            with_updater(loss)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
        # DDPG has no action key: the critic reads what the actor writes
        loss.set_keys(**{k: v for k, v in keys.items() if k != "observation" and (k != "action" or kind != "ddpg")})
    for name in [n for n, _ in ours.named_children() if n.startswith("target_")]:
        perturb(ours, name.removeprefix("target_"))
    theirs.load_state_dict(ours.state_dict())
    return ours, theirs


LOSSES = {"sac": SACLoss, "td3": TD3Loss, "ddpg": DDPGLoss}

#: (kind, constructor arguments, tensor keys, batch additions): settings the matmul path computes itself.
FAST_SETTINGS = [
    ("sac", {}, {}, ()),
    ("sac", {"loss_function": "l2", "alpha_init": 0.3}, {}, ()),
    ("sac", {"delay_actor": True, "delay_qvalue": False, "num_qvalue_nets": 3}, {}, ()),
    ("sac", {"fixed_alpha": True, "target_entropy": -0.5, "min_alpha": 0.5, "max_alpha": 2.0}, {}, ()),
    ("sac", {"reduction": "sum", "loss_function": "l1"}, {}, ("priority_weight",)),
    ("sac", {}, {"observation": "obs", "action": "act", "reward": "rew", "done": "end", "terminated": "term",
                 "priority": "prio"}, ("steps_to_next_obs", "mask")),
    ("td3", {}, {}, ()),
    ("td3", {"loss_function": "l2", "policy_noise": 0.5, "noise_clip": 0.3}, {}, ("priority_weight",)),
    ("td3", {"delay_actor": False, "delay_qvalue": False, "num_qvalue_nets": 3, "reduction": "sum"}, {}, ()),
    ("td3", {}, {"observation": "obs", "action": "act", "reward": "rew", "done": "end", "terminated": "term"},
     ("steps_to_next_obs", "mask")),
    ("ddpg", {}, {}, ()),
    ("ddpg", {"delay_actor": True, "loss_function": "smooth_l1"}, {}, ("priority_weight", "steps_to_next_obs")),
    ("ddpg", {"delay_value": False, "reduction": "sum"}, {}, ("mask",)),
]


def _batch_with(n: int, spec: Bounded, keys: dict, additions=()) -> TensorDict:
    batch = make_batch(n, spec=spec)
    renames = {"observation": [("observation",), ("next", "observation")], "action": [("action",)],
               "reward": [("next", "reward")], "done": [("next", "done")], "terminated": [("next", "terminated")]}
    for role, new in keys.items():
        for key in renames.get(role, []):
            batch.rename_key_(key, key[:-1] + (new,))
    if "priority_weight" in additions:
        batch["priority_weight"] = 0.1 + torch.rand(n)
    if "steps_to_next_obs" in additions:
        batch["steps_to_next_obs"] = torch.randint(1, 4, (n, 1))
    if "mask" in additions:
        batch["collector", "mask"] = torch.rand(n) < 0.8
    return batch


def _grads(loss, out) -> dict[tuple[str, str], torch.Tensor]:
    named = [(n, p) for n, p in loss.named_parameters()]
    grads = {}
    for term in [k for k in out.keys() if k.startswith("loss_") and out[k].requires_grad]:
        for (n, _), g in zip(named, torch.autograd.grad(out[term], [p for _, p in named], allow_unused=True, retain_graph=True)):
            if g is not None:
                grads[term, n] = g
    return grads


def _td_error(loss, td_error: torch.Tensor) -> torch.Tensor:
    """TorchRL's td_error as ours reads: |δ| for every loss, where TorchRL's TD3 and DDPG write δ²."""
    return td_error.sqrt() if isinstance(loss, (trl.TD3Loss, trl.DDPGLoss)) else td_error


def _assert_same_steps(ours, theirs, batch) -> None:
    """Two calls (the first checks the batch), each seeded alike: equal terms, diagnostics,
    gradients and written td_error."""
    assert ours.takes_fast_path(batch)
    mine, ref = batch.clone(), batch.clone()
    for call in range(2):
        torch.manual_seed(call)
        out = ours(mine)
        torch.manual_seed(call)
        expected = theirs(ref)
        assert {k for k in expected.keys() if k.startswith("loss_")} == {k for k in out.keys() if k.startswith("loss_")}
        for key in expected.keys():
            want = _td_error(theirs, expected[key]) if key == "td_error" else expected[key]
            torch.testing.assert_close(out[key], want, rtol=1e-5, atol=1e-5, msg=key)
        priority = theirs.tensor_keys.priority
        torch.testing.assert_close(mine[priority], _td_error(theirs, ref[priority]), rtol=1e-5, atol=1e-5)
        grads, ref_grads = _grads(ours, out), _grads(theirs, expected)
        assert grads.keys() == ref_grads.keys()
        for key, g in grads.items():
            torch.testing.assert_close(g, ref_grads[key], rtol=1e-4, atol=1e-5, msg=str(key))


@pytest.mark.parametrize("kind, ctor, keys, additions", FAST_SETTINGS)
def test_matmul_path_equals_torchrl_draw_for_draw(kind, ctor, keys, additions):
    torch.manual_seed(0)
    spec = box(asymmetric=True)
    ours, theirs = _loss_pair(kind, spec, ctor, keys)
    _assert_same_steps(ours, theirs, _batch_with(256, spec, keys, additions))


@pytest.mark.parametrize("kind", ["sac", "td3", "ddpg"])
def test_a_torchrl_mlp_critic_takes_the_matmul_path(kind):
    torch.manual_seed(2)
    spec = box(asymmetric=True)
    ours, theirs = _loss_pair(kind, spec, {}, critic=lambda: _torchrl_q())
    _assert_same_steps(ours, theirs, make_batch(128, spec=spec))


def _layer_norm_q() -> ValueOperator:
    """A critic with parameters outside Linear layers: not an MLP chain, so the general path."""
    net = MLP(in_features=OBS + ACT, out_features=1, num_cells=[WIDTH, WIDTH], norm_class=nn.LayerNorm,
              norm_kwargs={"normalized_shape": WIDTH})
    return ValueOperator(net, in_keys=["observation", "action"])


#: (kind, what changes, the path taken): where TorchRL's code runs instead of the matmul path.
PATHS = [
    ("sac", "nothing", True),
    ("sac", "reduction none", False),
    ("sac", "TD(lambda) target", False),
    ("sac", "[B, T] batch", False),
    ("sac", "skip_done_states", False),
    ("sac", "separate_losses", False),
    ("sac", "value network (v1)", False),
    ("sac", "critic with LayerNorm", False),
    ("td3", "nothing", True),
    ("td3", "TD(1) target", False),
    ("td3", "[B, T] batch", False),
    ("td3", "separate_losses", False),
    ("td3", "critic with LayerNorm", False),
    ("ddpg", "nothing", True),
    ("ddpg", "reduction none", False),
    ("ddpg", "TD(lambda) target", False),
    ("ddpg", "critic with LayerNorm", False),
]


@pytest.mark.parametrize("kind, change, fast", PATHS)
def test_which_settings_take_the_matmul_path(kind, change, fast):
    torch.manual_seed(1)
    spec = box()
    ctor = {
        "reduction none": {"reduction": "none", **({"scalar_output_mode": "exclude"} if kind == "sac" else {})},
        "skip_done_states": {"skip_done_states": True},
        "separate_losses": {"separate_losses": True},
    }.get(change, {})
    actor, q = _nets(kind, spec, critic=_layer_norm_q if "LayerNorm" in change else None)
    args = (actor, q, make_value(OBS, WIDTH)) if "v1" in change else (actor, q)
    loss = with_updater(LOSSES[kind](*args, **({"action_spec": spec} if kind != "ddpg" else {}), **ctor))
    if "TD(lambda)" in change:
        loss.make_value_estimator(ValueEstimators.TDLambda, gamma=GAMMA, lmbda=0.9)
    elif "TD(1)" in change:
        loss.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    batch = make_batch(32, spec=spec)
    if "[B, T]" in change:
        batch = batch.reshape(4, 8)
    assert loss.takes_fast_path(batch) == fast
    out = loss(batch)
    total = sum(v.sum() for k, v in out.items() if k.startswith("loss_") and v.requires_grad)
    total.backward()
    assert all(torch.isfinite(v).all() for k, v in out.items() if k.startswith("loss_"))
    assert ("q_value" in out.keys()) == fast  # the matmul path's diagnostics


@pytest.mark.parametrize("kind", ["td3", "ddpg"])
@pytest.mark.parametrize("critic", [None, _layer_norm_q], ids=["matmul path", "TorchRL's path"])
def test_deterministic_losses_write_the_absolute_td_error_as_priority(kind, critic):
    """Prioritized replay's priority is |δ| (Schaul et al. 2016), as for SAC, on either path;
    TorchRL's TD3Loss and DDPGLoss write δ²."""
    torch.manual_seed(5)
    spec = box()
    actor, q = _nets(kind, spec, critic=critic)
    extra = {"action_spec": spec, "policy_delay": 2} if kind == "td3" else {}
    loss = with_updater(LOSSES[kind](actor, q, **extra))
    for _ in range(2):  # TD3: a critic-only call, then one with the actor term
        batch = make_batch(32, spec=spec)
        out = loss(batch)
        delta = (out["pred_value"] - out["target_value"]).abs()
        torch.testing.assert_close(batch["td_error"], delta.max(0).values if delta.dim() == 2 else delta)
        if "td_error" in out.keys():
            torch.testing.assert_close(out["td_error"], batch["td_error"])


def test_sac_v1_as_published_trains_every_critic_on_the_whole_batch():
    torch.manual_seed(3)
    spec = box(asymmetric=True)
    actor, q, value = make_tanh_normal_actor(OBS, spec, WIDTH), make_qvalue(OBS, ACT, WIDTH), make_value(OBS, WIDTH)
    kwargs = dict(alpha_init=0.2, fixed_alpha=True, loss_function="l2", delay_qvalue=False)
    ours = with_updater(SACLoss(actor, q, value, paper_v1=True, gamma=GAMMA, **kwargs))
    theirs = with_updater(trl.SACLoss(copy.deepcopy(actor), copy.deepcopy(q), copy.deepcopy(value), **kwargs))
    theirs.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    with torch.no_grad():  # identical twin critics
        for p in ours.qvalue_network_params.values(True, True):
            p[1] = p[0]
    perturb(ours, "value_network_params")
    theirs.load_state_dict(ours.state_dict())
    batch = make_batch(8192, spec=spec)
    # TorchRL's v1 reshapes the batch into num_qvalue_nets chunks and trains Q_i on chunk i only;
    # Haarnoja et al. 2018 train every Q_i on the whole batch, summed over the critics. With
    # identical critics, ours is exactly num_qvalue_nets × theirs: the v1 target r + γ(1−d)V⁻(s')
    # draws no action.
    torch.manual_seed(4)
    out = ours(batch.clone())
    torch.manual_seed(4)
    ref = theirs(batch.clone())
    torch.testing.assert_close(out["loss_qvalue"], 2 * ref["loss_qvalue"], rtol=1e-5, atol=1e-6)
    for key in ("loss_value", "loss_actor", "loss_alpha"):  # the rest is TorchRL's
        torch.testing.assert_close(out[key], ref[key], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="value_network"):
        SACLoss(actor, q, paper_v1=True)


@pytest.mark.parametrize("low, high", [(-1.0, 1.0), (-2.0, 4.0)])
def test_td3_relative_noise_is_torchrl_noise_in_half_ranges(low, high):
    """Fujimoto et al. 2018's code: σ and c are fractions of the action half-range."""
    torch.manual_seed(5)
    spec = Bounded(torch.full((ACT,), low), torch.full((ACT,), high), shape=(ACT,))
    half_range = (high - low) / 2
    actor, q = make_deterministic_actor(OBS, spec, WIDTH), make_qvalue(OBS, ACT, WIDTH)
    ours = with_updater(TD3Loss(actor, q, action_spec=spec, relative_noise=True, policy_noise=0.2, noise_clip=0.5))
    theirs = with_updater(trl.TD3Loss(copy.deepcopy(actor), copy.deepcopy(q), action_spec=spec,
                                      policy_noise=0.2 * half_range, noise_clip=0.5 * half_range))
    perturb(ours, "actor_network_params")
    theirs.load_state_dict(ours.state_dict())
    batch = make_batch(256, spec=spec)
    for loss in (ours, theirs):
        torch.manual_seed(6)
        loss.out = loss(batch.clone())
    torch.testing.assert_close(ours.out["target_value"], theirs.out["target_value"], rtol=1e-5, atol=1e-5)
    ours = ours.double()  # σ and c follow the loss's dtype and device
    assert ours.policy_noise.dtype == torch.float64


# --------------------------------------------------------------------------------------------
# 2. Each loss term reaches only its own parameters
# --------------------------------------------------------------------------------------------


def _build(kind: str, spec: Bounded | None = None, **kwargs):
    """A loss as the pipeline configures it (the papers' settings, squared error), plus ``kwargs``."""
    spec = box() if spec is None else spec
    torch.manual_seed(10)
    gamma = kwargs.pop("gamma", GAMMA)
    kwargs = {"loss_function": "l2", **ALGORITHMS[kind].paper_settings, **kwargs}
    if kind in ("sac", "sac_v1"):
        value = make_value(OBS, WIDTH) if kind == "sac_v1" else None
        actor = make_tanh_normal_actor(OBS, spec, WIDTH)
        loss = SACLoss(actor, make_qvalue(OBS, ACT, WIDTH), value, **kwargs)
    elif kind == "td3":
        loss = TD3Loss(make_deterministic_actor(OBS, spec, WIDTH), make_qvalue(OBS, ACT, WIDTH), action_spec=spec, **kwargs)
    elif kind == "ddpg":
        loss = DDPGLoss(make_deterministic_actor(OBS, spec, WIDTH), make_qvalue(OBS, ACT, WIDTH), **kwargs)
    else:
        raise ValueError(kind)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return with_updater(loss)


@pytest.mark.parametrize(
    "kind, kwargs, expected",
    [
        ("sac", {}, {"loss_qvalue": {"qvalue"}, "loss_actor": {"actor"}, "loss_alpha": {"log_alpha"}}),
        (
            "sac_v1",
            {},
            {
                "loss_qvalue": {"qvalue"},
                "loss_actor": {"actor"},
                "loss_alpha": {"log_alpha"},
                "loss_value": {"value"},
            },
        ),
        (
            "sac_v1",
            {"fixed_alpha": True, "alpha_init": 0.2},
            {
                "loss_qvalue": {"qvalue"},
                "loss_actor": {"actor"},
                "loss_alpha": set(),  # α is fixed: no gradient path at all
                "loss_value": {"value"},
            },
        ),
        ("td3", {"policy_delay": 2}, {"loss_qvalue": {"qvalue"}, "loss_actor": {"actor"}}),
        ("ddpg", {}, {"loss_value": {"value"}, "loss_actor": {"actor"}}),
    ],
)
def test_each_term_reaches_only_its_parameters(kind, kwargs, expected):
    loss = _build(kind, **kwargs)
    torch.manual_seed(11)
    batch = make_batch(64)
    out = loss(batch)
    if kind == "td3":
        assert "loss_actor" not in out.keys()
        out = loss(batch)  # the second call is an actor step
    assert {k for k in out.keys() if k.startswith("loss_")} == set(expected)
    for term, groups in expected.items():
        assert grad_groups(loss, out[term]) == groups, term
    for k in out.keys():
        if not k.startswith("loss_"):
            assert not out[k].requires_grad, k  # diagnostics are detached


# --------------------------------------------------------------------------------------------
# 3. The input batch is read, and only its td_error (the priority key) is written
# --------------------------------------------------------------------------------------------


def _nonstandard_actor(net: nn.Module, spec: Bounded) -> ProbabilisticActor:
    """A TanhNormal actor whose first module is a TensorDictSequential: not the fast path."""
    module = TensorDictSequential(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    )


@pytest.mark.parametrize("kind", ["sac", "sac_v1", "sac_slow", "td3", "ddpg"])
def test_batch_is_unchanged_but_for_its_td_error(kind):
    if kind == "sac_slow":
        torch.manual_seed(12)
        spec = box()
        net = nn.Sequential(mlp(OBS, 2 * ACT, WIDTH), NormalParamExtractor())
        loss = with_updater(SACLoss(_nonstandard_actor(net, spec), make_qvalue(OBS, ACT, WIDTH)))
        assert loss._head is None
    else:
        loss = _build(kind, **({"policy_delay": 1} if kind == "td3" else {}))
    torch.manual_seed(13)
    batch = make_batch(32)
    before = batch.clone()
    out = loss(batch)
    sum(v for k, v in out.items() if k.startswith("loss_") and v.requires_grad).backward()
    # TorchRL's code (SAC v1 here) also leaves the actor's intermediate outputs in the batch
    written = {"td_error"} | ({"loc", "scale"} if kind == "sac_v1" else set())
    assert set(batch.keys(True, True)) == set(before.keys(True, True)) | written
    for key in before.keys(True, True):
        assert torch.equal(batch.get(key), before.get(key)), key
    assert batch["td_error"].shape == (32,) and not batch["td_error"].requires_grad


# --------------------------------------------------------------------------------------------
# 4. The tanh-normal sample and its log-probability
# --------------------------------------------------------------------------------------------


def _exact_log_prob(loc, scale, low, high, u):
    """log N(u; μ, σ) − log|da/du| with da/du from autograd, in float64."""
    loc, scale, low, high = (t.double() for t in (loc, scale, low, high))
    u = u.double().detach().requires_grad_(True)
    a = (high + low) / 2 + (high - low) / 2 * torch.tanh(u)
    (dadu,) = torch.autograd.grad(a.sum(), u)  # the Jacobian is diagonal
    log_normal = torch.distributions.Normal(loc, scale).log_prob(u.detach())
    return a.detach(), (log_normal - dadu.abs().log()).sum(-1)


def test_tanh_normal_log_prob_is_the_change_of_variables():
    torch.manual_seed(20)
    spec = box(6, asymmetric=True)
    low, high = spec.space.low, spec.space.high
    loc = 1.5 * torch.randn(512, 6, dtype=torch.float64)
    scale = (0.2 + torch.rand(512, 6, dtype=torch.float64))
    torch.manual_seed(21)
    action, log_prob = tanh_normal_rsample(loc, scale, low.double(), high.double())
    torch.manual_seed(21)
    u = loc + scale * torch.randn_like(loc)  # the same draw
    assert u.abs().max() < 12  # moderate: the float64 autograd Jacobian is accurate
    ref_action, ref_log_prob = _exact_log_prob(loc, scale, low, high, u)
    torch.testing.assert_close(action, ref_action, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(log_prob, ref_log_prob, rtol=1e-9, atol=1e-9)

    # float32, the training dtype, agrees with the float64 reference on its own draw
    loc32, scale32 = loc.float(), scale.float()
    torch.manual_seed(21)
    action32, log_prob32 = tanh_normal_rsample(loc32, scale32, low, high)
    torch.manual_seed(21)
    u32 = loc32 + scale32 * torch.randn_like(loc32)
    ref_action32, ref_log_prob32 = _exact_log_prob(loc32, scale32, low, high, u32)
    assert action32.dtype == log_prob32.dtype == torch.float32
    torch.testing.assert_close(action32.double(), ref_action32, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(log_prob32.double(), ref_log_prob32, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("mean", [50.0, -50.0, 1e4, -1e4])
def test_tanh_normal_extreme_means_stay_bounded_and_finite(mean):
    torch.manual_seed(22)
    spec = box(6, asymmetric=True)
    low, high = spec.space.low, spec.space.high
    loc = torch.full((256, 6), mean, requires_grad=True)
    scale = torch.full((256, 6), 1.0, requires_grad=True)
    torch.manual_seed(23)
    action, log_prob = tanh_normal_rsample(loc, scale, low, high)
    assert torch.isfinite(action).all() and torch.isfinite(log_prob).all()
    assert ((action >= low) & (action <= high)).all()
    loc.grad = None
    log_prob.sum().backward()
    assert torch.isfinite(loc.grad).all() and torch.isfinite(scale.grad).all()
    if abs(mean) <= 50:
        # −log(1 − tanh²u) = 2 log cosh u, exact in float64 for |u| ≲ 700
        torch.manual_seed(23)
        u = (loc + scale * torch.randn_like(loc)).detach().double()
        ref = (
            torch.distributions.Normal(loc.detach().double(), 1.0).log_prob(u)
            - ((high - low) / 2).double().log()
            + 2 * torch.cosh(u).log()
        ).sum(-1)
        torch.testing.assert_close(log_prob.detach().double(), ref, rtol=1e-5, atol=1e-2)


def test_tanh_normal_matches_torchrl_rsample_and_log_prob():
    torch.manual_seed(24)
    spec = box(6, asymmetric=True)
    low, high = spec.space.low, spec.space.high
    loc, scale = torch.randn(1024, 6), 0.2 + torch.rand(1024, 6)
    torch.manual_seed(25)
    action, log_prob = tanh_normal_rsample(loc, scale, low, high)
    torch.manual_seed(25)  # the same draw: both sample loc + scale · N(0, 1)
    ref_action, ref_log_prob = rsample_and_log_prob(TanhNormal(loc, scale, low=low, high=high))
    torch.testing.assert_close(action, ref_action, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(log_prob, ref_log_prob, rtol=1e-4, atol=1e-4)


def test_torchrl_log_prob_of_a_saturated_action_is_wrong():
    """Why the fast path scores the pre-tanh sample: inverting a saturated tanh loses u."""
    torch.manual_seed(26)
    loc, scale = torch.full((64, 2), 20.0), torch.full((64, 2), 0.5)
    low, high = -torch.ones(2), torch.ones(2)
    torch.manual_seed(27)
    action, log_prob = tanh_normal_rsample(loc, scale, low, high)
    assert (action.abs() == 1).all()  # saturated in float32
    torch.manual_seed(27)
    u = loc + scale * torch.randn_like(loc)
    u = u.double()
    exact = (torch.distributions.Normal(loc.double(), 0.5).log_prob(u) + 2 * torch.cosh(u).log()).sum(-1)
    torch.testing.assert_close(log_prob.double(), exact, rtol=1e-5, atol=1e-2)
    plain = TanhNormal(loc, scale, low=low, high=high).log_prob(action)
    assert ((plain.double() - exact).abs() > 10).all()


def test_actor_distribution_path_equals_the_matmul_path_draw_for_draw():
    torch.manual_seed(28)
    spec = box(asymmetric=True)
    net = nn.Sequential(
        mlp(OBS, 2 * ACT, WIDTH), NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4)
    )
    fast_actor = ProbabilisticActor(
        TensorDictModule(copy.deepcopy(net), in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    )
    q = make_qvalue(OBS, ACT, WIDTH)
    fast = with_updater(SACLoss(fast_actor, q, alpha_init=0.5, gamma=GAMMA))
    slow_actor = _nonstandard_actor(copy.deepcopy(net), spec)
    slow = with_updater(SACLoss(slow_actor, copy.deepcopy(q), alpha_init=0.5, gamma=GAMMA))
    assert fast._head is not None and slow._head is None
    perturb(fast, "qvalue_network_params")
    copy_params(slow.qvalue_network_params, fast.qvalue_network_params)
    copy_params(slow.target_qvalue_network_params, fast.target_qvalue_network_params)
    a = [p for p in fast.actor_network_params.values(True, True)]
    b = [p for p in slow.actor_network_params.values(True, True)]
    assert len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b))

    batch = make_batch(1024, spec=spec)
    torch.manual_seed(29)
    mine = fast(batch.clone())
    torch.manual_seed(29)
    ref = slow(batch.clone())
    for k in ("loss_qvalue", "loss_actor", "loss_alpha", "entropy", "q_target"):
        torch.testing.assert_close(mine[k], ref[k], rtol=1e-4, atol=1e-4, msg=k)


# --------------------------------------------------------------------------------------------
# 5. Temperature: target entropy and the direction of α
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [1, 6])
def test_target_entropy_defaults_to_minus_action_dim(dim):
    torch.manual_seed(30)
    spec = box(dim)
    loss = SACLoss(make_tanh_normal_actor(OBS, spec, WIDTH), make_qvalue(OBS, dim, WIDTH))
    assert loss.target_entropy.item() == -float(dim)
    loss = SACLoss(
        make_tanh_normal_actor(OBS, spec, WIDTH), make_qvalue(OBS, dim, WIDTH), target_entropy=0.5
    )
    assert loss.target_entropy.item() == 0.5


def _force_scale(loss: SACLoss, raw: float) -> None:
    """Make the policy's pre-softplus scale output the constant ``raw`` (loc 0)."""
    params = loss.actor_network_params
    (weight_key,) = [k for k in params.keys(True, True) if params.get(k).shape == (2 * ACT, WIDTH)]
    (bias_key,) = [k for k in params.keys(True, True) if params.get(k).shape == (2 * ACT,)]
    with torch.no_grad():
        params.get(weight_key).zero_()
        bias = params.get(bias_key)
        bias[:ACT] = 0.0
        bias[ACT:] = raw


@pytest.mark.parametrize(
    "raw_scale, target_entropy, rises",
    [
        (-30.0, "auto", True),  # σ ≈ 1e-4: entropy ≈ −15 < −dim(A), α must rise
        (0.0, 50.0, True),  # any policy is below a target of +50
        (0.0, -50.0, False),  # σ ≈ 1: entropy ≈ 1 > −50, α must fall
    ],
)
def test_alpha_moves_towards_the_target_entropy(raw_scale, target_entropy, rises):
    loss = _build("sac", alpha_init=0.5, target_entropy=target_entropy)
    _force_scale(loss, raw_scale)
    torch.manual_seed(31)
    out = loss(make_batch(256))
    entropy = out["entropy"].item()
    assert (entropy < loss.target_entropy.item()) == rises
    opt = torch.optim.SGD([loss.log_alpha], lr=0.01)
    before = loss.log_alpha.item()
    opt.zero_grad()
    out["loss_alpha"].backward()
    opt.step()
    after = loss.log_alpha.item()
    assert (after > before) if rises else (after < before)
    # d loss_alpha / d log α = H − H₀
    assert loss.log_alpha.grad.item() == pytest.approx(entropy - loss.target_entropy.item(), rel=1e-5)


def test_fixed_alpha_does_not_move():
    loss = _build("sac", fixed_alpha=True, alpha_init=0.2)
    assert "log_alpha" in dict(loss.named_buffers())
    assert "log_alpha" not in dict(loss.named_parameters())
    torch.manual_seed(32)
    out = loss(make_batch(64))
    assert not out["loss_alpha"].requires_grad
    assert out["alpha"].item() == pytest.approx(0.2)
    opt = torch.optim.Adam(loss.parameters(), lr=0.1)
    total = sum(v for k, v in out.items() if k.startswith("loss_") and v.requires_grad)
    total.backward()
    opt.step()
    assert loss.log_alpha.item() == pytest.approx(math.log(0.2))
    assert loss(make_batch(64))["alpha"].item() == pytest.approx(0.2)


# --------------------------------------------------------------------------------------------
# 6. Soft target updates
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kind, targets",
    [
        ("sac", ["qvalue_network_params"]),
        ("sac_v1", ["value_network_params"]),
        ("td3", ["actor_network_params", "qvalue_network_params"]),
        ("ddpg", ["actor_network_params", "value_network_params"]),
    ],
)
@pytest.mark.parametrize("updater_class", [SoftUpdate, ForeachSoftUpdate])
def test_soft_update_moves_targets_by_tau(kind, targets, updater_class):
    loss = _build(kind)
    names = {n.removeprefix("target_") for n, _ in loss.named_children() if n.startswith("target_")}
    assert names == set(targets)
    # TorchRL's updater copies online → target when it is built (init_), so build it first, then
    # move the targets away from the online nets.
    updater = updater_class(loss, tau=0.1)
    torch.manual_seed(40)
    for name in targets:
        perturb(loss, name, 0.5)
    for _ in range(2):  # ForeachSoftUpdate gathers its tensors on the first step, reuses them after
        old = {n: getattr(loss, "target_" + n).clone() for n in targets}
        online = {n: getattr(loss, n).clone() for n in targets}
        for n in targets:
            assert_differs(old[n], online[n])
        updater.step()
        for n in targets:
            target = getattr(loss, "target_" + n)
            for key in old[n].keys(True, True):
                expected = 0.9 * old[n].get(key) + 0.1 * online[n].get(key)
                torch.testing.assert_close(target.get(key), expected, rtol=1e-6, atol=1e-7)
                torch.testing.assert_close(getattr(loss, n).get(key), online[n].get(key), rtol=0, atol=0)


# --------------------------------------------------------------------------------------------
# 7. TD3's delayed actor term
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay, actor_calls", [(2, [2, 4, 6]), (3, [3, 6]), (1, [1, 2, 3, 4, 5, 6])])
def test_td3_actor_term_every_policy_delay_calls(delay, actor_calls):
    loss = _build("td3", policy_delay=delay)
    torch.manual_seed(50)
    batch = make_batch(16)
    present = [i for i in range(1, 7) if "loss_actor" in loss(batch).keys()]
    assert present == actor_calls


# DDPG's single phase is TD3's without the delay: its case runs with -m slow.
@pytest.mark.parametrize("algo, delay", [("td3", 2), pytest.param("ddpg", 1, marks=pytest.mark.slow)])
def test_compiled_delayed_actor_compiles_once_per_phase(algo, delay):
    """A growing call count was a guard of the compiled loss: TD3 recompiled at every update
    until dynamo's limit of 8, then ran eager; the phase takes ``policy_delay`` values."""
    from torch._dynamo.testing import CompileCounter

    torch._dynamo.reset()
    loss = _build(algo, policy_delay=delay) if algo == "td3" else _build(algo)
    counter = CompileCounter()
    compiled = torch.compile(loss, backend=counter)
    batch = make_batch(16)
    present = ["loss_actor" in compiled(batch).keys() for _ in range(2 * delay)]
    frames = counter.frame_count
    present += ["loss_actor" in compiled(batch).keys() for _ in range(4 * delay)]
    assert counter.frame_count == frames, "no compilation after the first round of phases"
    assert present == [i % delay == delay - 1 for i in range(6 * delay)]


def test_ddpg_actor_term_every_call():
    loss = _build("ddpg")
    torch.manual_seed(51)
    batch = make_batch(16)
    assert all("loss_actor" in loss(batch).keys() for _ in range(3))


@pytest.mark.parametrize("delay, calls_before", [(2, 1), (3, 4)])
def test_td3_phase_survives_state_dict(delay, calls_before):
    loss = _build("td3", policy_delay=delay)
    torch.manual_seed(52)
    batch = make_batch(16)
    for _ in range(calls_before):
        loss(batch)
    resumed = _build("td3", policy_delay=delay)
    resumed.load_state_dict(loss.state_dict())
    calls = range(calls_before + 1, calls_before + 7)
    expected = [i for i in calls if i % delay == 0]
    got_resumed = [i for i in calls if "loss_actor" in resumed(batch).keys()]
    got_original = [i for i in calls if "loss_actor" in loss(batch).keys()]
    assert got_resumed == got_original == expected


# --------------------------------------------------------------------------------------------
# 8. Termination stops the bootstrap, truncation does not
# --------------------------------------------------------------------------------------------


def _all(value: bool, n: int) -> torch.Tensor:
    return torch.full((n, 1), value, dtype=torch.bool)


@pytest.mark.parametrize("kind", ["sac", "td3", "ddpg"])
def test_terminated_target_is_the_reward(kind):
    loss = _build(kind, gamma=GAMMA)
    torch.manual_seed(60)
    batch = make_batch(64, terminated=_all(True, 64), truncated=_all(False, 64))
    out = loss(batch)
    assert out["q_target"].item() == pytest.approx(batch["next", "reward"].mean().item(), abs=1e-6)
    # truncation only: done but not terminated, so the target bootstraps
    batch = make_batch(64, terminated=_all(False, 64), truncated=_all(True, 64))
    assert batch["next", "done"].all()
    out = loss(batch)
    assert abs(out["q_target"].item() - batch["next", "reward"].mean().item()) > 1e-3


def test_truncated_target_bootstraps_exactly():
    """TD3 without smoothing noise: y = r + γ min_i Q⁻_i(s', μ⁻(s')), computed here module by module."""
    loss = _build("td3", gamma=GAMMA, policy_noise=0.0)
    torch.manual_seed(61)
    perturb(loss, "actor_network_params")
    perturb(loss, "qvalue_network_params")
    batch = make_batch(64, terminated=_all(False, 64), truncated=_all(True, 64))
    nxt = batch["next"].select("observation").clone()
    with torch.no_grad():
        with loss.target_actor_network_params.to_module(loss.actor_network):
            next_action = loss.actor_network(nxt)["action"]
        qs = []
        for i in range(loss.num_qvalue_nets):
            td = TensorDict(observation=nxt["observation"], action=next_action, batch_size=[64])
            with loss.target_qvalue_network_params[i].to_module(loss.qvalue_network):
                qs.append(loss.qvalue_network(td)["state_action_value"].squeeze(-1))
    expected = batch["next", "reward"].squeeze(-1) + GAMMA * torch.stack(qs).min(0).values
    out = loss(batch)
    torch.testing.assert_close(out["q_target"], expected.mean(), rtol=1e-5, atol=1e-6)


def test_td_target_masks_terminated_rows_only():
    loss = _build("sac", gamma=GAMMA)
    torch.manual_seed(62)
    terminated = torch.tensor([[True], [False], [False], [True]])
    truncated = torch.tensor([[False], [True], [False], [True]])
    batch = make_batch(4, terminated=terminated, truncated=truncated)
    next_value = torch.tensor([5.0, 5.0, 5.0, 5.0])
    reward = batch["next", "reward"].squeeze(-1)
    expected = reward + GAMMA * 5.0 * torch.tensor([0.0, 1.0, 1.0, 0.0])
    torch.testing.assert_close(loss.td_target(batch, next_value), expected)


# --------------------------------------------------------------------------------------------
# 9. Bad batches name the culprit
# --------------------------------------------------------------------------------------------

KINDS = ["sac", "sac_v1", "td3", "ddpg"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "key", ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done")]
)
def test_missing_key_raises_batch_error(kind, key):
    loss = _build(kind)
    torch.manual_seed(70)
    batch = make_batch(8).exclude(key)
    with pytest.raises(BatchError, match=re.escape(repr(key))):
        loss(batch)


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_observation_size_raises_batch_error(kind):
    loss = _build(kind)
    torch.manual_seed(71)
    with pytest.raises(BatchError, match="'observation'"):
        loss(make_batch(8, obs_dim=5))
    batch = make_batch(8)
    batch["next", "observation"] = torch.randn(8, 5)
    with pytest.raises(BatchError, match=re.escape("('next', 'observation')")):
        loss(batch)


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_action_size_raises_batch_error(kind):
    loss = _build(kind)
    torch.manual_seed(72)
    batch = make_batch(8)
    batch["action"] = torch.rand(8, ACT + 1)
    with pytest.raises(BatchError, match="'action'"):
        loss(batch)


# --------------------------------------------------------------------------------------------
# 10. TorchRL-built networks plug in
# --------------------------------------------------------------------------------------------


def _torchrl_q() -> ValueOperator:
    net = MLP(in_features=OBS + ACT, out_features=1, num_cells=[WIDTH, WIDTH])
    return ValueOperator(net, in_keys=["observation", "action"])


def _assert_trains(loss, batch, groups: set[str]) -> None:
    out = loss(batch)
    for k in out.keys():
        assert torch.isfinite(out[k]).all(), k
    total = sum(v for k, v in out.items() if k.startswith("loss_") and v.requires_grad)
    total.backward()
    reached = set()
    for n, p in loss.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), n
        if p.grad is not None and p.grad.abs().sum() > 0:
            reached.add(_GROUP[n.split(".")[0]])
    assert reached == groups


def test_torchrl_built_networks_plug_in():
    torch.manual_seed(80)
    spec = box(asymmetric=True)
    policy_module = TensorDictModule(
        nn.Sequential(
            MLP(in_features=OBS, out_features=2 * ACT, num_cells=[WIDTH, WIDTH]), NormalParamExtractor()
        ),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        policy_module,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    )
    value = ValueOperator(MLP(in_features=OBS, out_features=1, num_cells=[WIDTH]), in_keys=["observation"])
    batch = make_batch(32, spec=spec)

    sac = with_updater(SACLoss(copy.deepcopy(actor), _torchrl_q()))
    _assert_trains(sac, batch, {"actor", "qvalue", "log_alpha"})
    sac_v1 = with_updater(SACLoss(copy.deepcopy(actor), _torchrl_q(), value))
    _assert_trains(sac_v1, batch, {"actor", "qvalue", "log_alpha", "value"})

    det_actor = TensorDictSequential(
        TensorDictModule(
            MLP(in_features=OBS, out_features=ACT, num_cells=[WIDTH, WIDTH]), ["observation"], ["param"]
        ),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=spec),
    )
    td3 = with_updater(TD3Loss(det_actor, _torchrl_q(), action_spec=spec, policy_delay=1))
    _assert_trains(td3, batch, {"actor", "qvalue"})
    ddpg = with_updater(DDPGLoss(copy.deepcopy(det_actor), _torchrl_q()))
    _assert_trains(ddpg, batch, {"actor", "value"})


# --------------------------------------------------------------------------------------------
# 11. The actor's matmul path equals its distribution
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("log_sigma_bounds", [None, (-1.0, 0.5)])
def test_sac_actor_matmul_path_equals_its_distribution_path(log_sigma_bounds):
    torch.manual_seed(91)
    spec = box(asymmetric=True)
    actor = make_tanh_normal_actor(OBS, spec, WIDTH, log_sigma_bounds=log_sigma_bounds)
    with torch.no_grad():  # log σ spread over [-3, 3], across both bounds
        actor.module[0].module[0][-1].bias[ACT:] = torch.linspace(-3, 3, ACT)
    loss = with_updater(SACLoss(actor, make_qvalue(OBS, ACT, WIDTH)))
    td = make_batch(64, spec=spec).select("observation")
    with torch.no_grad(), loss.actor_network_params.to_module(loss.actor_network):
        module_out = loss.actor_network.module[0](td.clone())
    loc, scale = loss._head(loss.actor_network_params, td["observation"])
    torch.testing.assert_close(loc, module_out["loc"], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(scale, module_out["scale"], rtol=1e-6, atol=1e-6)
    if log_sigma_bounds is not None:
        assert scale.min() >= math.exp(-1.0) - 1e-6 and scale.max() <= math.exp(0.5) + 1e-6
        assert (scale == math.exp(-1.0)).any() and (scale == math.exp(0.5)).any()


def test_log_sigma_bounds_clamp_the_spread_that_softplus_leaves_unbounded():
    """TorchRL's biased softplus has a floor of 0.01 and no ceiling; the SAC paper's code clamps
    log σ to [−20, 2]. Inside the bounds σ = exp(log σ) and the gradient flows; outside, the
    bound holds and no gradient pushes σ further."""
    log_sigma = torch.tensor([-50.0, -1.0, 1.0, 50.0])
    raw = torch.cat([torch.zeros(4), log_sigma]).requires_grad_()  # μ, then log σ
    _, softplus_scale = make_tanh_normal_actor(OBS, box(4), WIDTH).module[0].module[1](raw)
    assert softplus_scale[-1].item() > 40 and softplus_scale[0].item() == pytest.approx(0.01)
    actor = make_tanh_normal_actor(OBS, box(4), WIDTH, log_sigma_bounds=(-20.0, 2.0))
    _, scale = actor.module[0].module[1](raw)
    torch.testing.assert_close(scale, log_sigma.clamp(-20, 2).exp(), rtol=1e-6, atol=0)
    scale.sum().backward()
    assert raw.grad[4:].tolist() == [0.0, pytest.approx(math.exp(-1)), pytest.approx(math.exp(1)), 0.0]
    # no parameters of its own: a checkpoint of either actor loads into the other
    actor.load_state_dict(make_tanh_normal_actor(OBS, box(4), WIDTH).state_dict(), strict=True)


def test_losses_follow_their_parameters_to_a_new_dtype():
    """``.to()`` replaces the parameter tensors; the matmul path must not keep the old ones."""
    loss = _build("sac")
    batch = make_batch(16)
    loss(batch)  # the chains read (and keep) the float32 weights
    loss = loss.double()
    out = loss(batch.apply(lambda x: x.double() if x.is_floating_point() else x))
    assert out["loss_qvalue"].dtype == torch.float64 and torch.isfinite(out["loss_qvalue"])


def test_learner_target_updates_act_on_the_restored_weights():
    """The foreach updater holds the loss's tensors: a restore must copy into them, not replace them."""
    from pipeline.learner import Learner

    batch = make_batch(32)
    learners = [Learner(_build("sac"), lr=1e-2, tau=0.5, device=torch.device("cpu")) for _ in range(2)]
    for learner in learners:
        learner.update(batch)  # the updater has gathered its tensors
    trained, restored = learners
    for _ in range(3):
        trained.update(batch)
    restored.load_state_dict(copy.deepcopy(trained.state_dict()))
    loss = restored.loss
    before = loss.target_qvalue_network_params.clone()
    restored.target_updater.step()
    for key in before.keys(True, True):
        expected = 0.5 * before.get(key) + 0.5 * trained.loss.qvalue_network_params.get(key)
        torch.testing.assert_close(loss.target_qvalue_network_params.get(key), expected)


# SAC v1 compiles the largest graph (its value network too): 44 s on 2 cores.
# TD3's graph is compiled in the default run by test_compiled_delayed_actor_compiles_once_per_phase and
# test_compiling_ahead_touches_no_state_and_leaves_nothing_to_compile_at_the_updates; DDPG's is TD3's
# without the twin critic and the delay.
@pytest.mark.parametrize("kind", ["sac", *(pytest.param(k, marks=pytest.mark.slow) for k in ("td3", "ddpg", "sac_v1"))])
def test_compiled_learner_takes_the_eager_steps(kind):
    """``compile=true`` trains the same: the loss and its gradients as one graph take the eager
    gradients, the compiled loss draws its noise from the eager generator, and it
    writes the same td_error into the batch, for prioritized replay."""
    from pipeline.learner import Learner

    torch._dynamo.reset()
    batch = make_batch(32).to("cpu")  # the learner's device, as the sampled batches are
    batch["priority_weight"] = 0.5 + torch.rand(32)
    runs, td_errors = [], []
    for compile in (False, True):
        learner = Learner(_build(kind), lr=1e-2, tau=0.5, device=torch.device("cpu"), compile=compile)
        torch.manual_seed(60)
        for _ in range(3):
            learner.update(batch)
        runs.append(learner.loss.state_dict())
        td_errors.append(batch["td_error"].clone())
    torch.testing.assert_close(td_errors[1], td_errors[0], rtol=1e-4, atol=1e-5)
    eager, compiled = runs
    assert eager.keys() == compiled.keys()
    for key in eager:
        torch.testing.assert_close(compiled[key], eager[key], rtol=1e-4, atol=1e-5, msg=key)


@pytest.mark.parametrize("kind", ["sac", "td3"])
def test_compiling_ahead_touches_no_state_and_leaves_nothing_to_compile_at_the_updates(kind, monkeypatch):
    """``compile_ahead`` traces the step in a thread while the workers start: the parameters,
    optimizer and counts stay as they were, and every version of the step (TD3's two phases) is
    compiled by the time ``compiled()`` is true."""
    from torch._dynamo.testing import CompileCounter

    from pipeline.learner import Learner

    counter, compile = CompileCounter(), torch.compile
    monkeypatch.setattr(torch, "compile", lambda model, options=None: compile(model, backend=counter))
    torch._dynamo.reset()
    loss = _build(kind, policy_delay=2) if kind == "td3" else _build(kind)
    learner = Learner(loss, lr=1e-2, tau=0.5, device=torch.device("cpu"), compile=True)
    before = {k: v.clone() for k, v in learner.loss.state_dict().items()}
    batch = make_batch(32)
    assert learner.compile_ahead(batch) and not learner.compile_ahead(batch)
    assert learner.compiled(timeout=120)
    assert learner.updates == 0 and not learner.optimizer.state
    for key, value in learner.loss.state_dict().items():
        torch.testing.assert_close(value, before[key], rtol=0, atol=0, msg=key)
    frames = counter.frame_count
    assert frames >= (2 if kind == "td3" else 1)
    for _ in range(4):
        learner.update(batch)
    assert counter.frame_count == frames, "an update compiled what the thread had not"


def test_a_compilation_that_fails_ahead_leaves_the_eager_update_with_a_warning(caplog):
    from pipeline.learner import Learner

    learner = Learner(_build("sac"), lr=1e-2, tau=0.5, device=torch.device("cpu"), compile=True)

    def no_compiler(batch):
        raise RuntimeError("no C++ compiler")

    learner._step = no_compiler
    assert learner.compile_ahead(make_batch(32)) and learner.compiled(timeout=60)
    assert "could not be compiled (RuntimeError: no C++ compiler); it runs eager" in caplog.text
    learner.update(make_batch(32))
    assert learner.updates == 1


@pytest.mark.slow
def test_a_process_compiles_more_than_eight_losses(monkeypatch):
    """TorchRL wraps every loss's forward in one function, of which dynamo kept 8 compiled
    versions: the bench compiles 12 learners, and from the ninth on they ran eager.

    The limit is set through torch's own ``config.patch``: pytest's ``monkeypatch`` reads a
    module's ``__dict__``, where torch's configs are not, and so deletes the setting on undo,
    hiding it from every later test in the process."""
    from torch._dynamo.testing import CompileCounter

    from pipeline.learner import Learner

    counter, compile = CompileCounter(), torch.compile
    monkeypatch.setattr(torch, "compile", lambda model, options=None: compile(model, backend=counter))
    torch._dynamo.reset()
    batch = make_batch(16)
    with torch._dynamo.config.patch(recompile_limit=8):
        for _ in range(10):
            Learner(_build("ddpg"), lr=1e-3, tau=0.1, device=torch.device("cpu"), compile=True).update(batch)
    assert counter.frame_count == 10
    assert torch._dynamo.config.recompile_limit >= 8  # still there for the next test to read
