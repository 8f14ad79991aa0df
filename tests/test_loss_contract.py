"""Our losses where TorchRL's are expected: constructor, estimators, keys, priorities, n-step,
target updaters, the user's modules and checkpoints that cross-load."""

from __future__ import annotations

import copy
import inspect

import pytest
import torch
import torchrl.objectives as trl
from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer
from torchrl.modules import Actor
from torchrl.objectives import HardUpdate, SoftUpdate, ValueEstimators

from losses import BatchError, DDPGLoss, SACLoss, TD3Loss, make_deterministic_actor, make_qvalue, make_tanh_normal_actor
from losses.networks import make_value
from tests.test_losses import ACT, GAMMA, OBS, WIDTH, box, make_batch, perturb

OURS = {"sac": SACLoss, "td3": TD3Loss, "ddpg": DDPGLoss}
TORCHRL = {"sac": trl.SACLoss, "td3": trl.TD3Loss, "ddpg": trl.DDPGLoss}
#: What ours take beyond TorchRL's signature (each a documented improvement, off by default).
EXTRA = {"sac": {"paper_v1": False}, "td3": {"policy_delay": 1, "relative_noise": False}, "ddpg": {}}


def _build(kind: str, **kwargs):
    torch.manual_seed(0)
    spec = box()
    actor = make_tanh_normal_actor(OBS, spec, WIDTH) if kind == "sac" else make_deterministic_actor(OBS, spec, WIDTH)
    extra = {"action_spec": spec} if kind != "ddpg" else {}
    return OURS[kind](actor, make_qvalue(OBS, ACT, WIDTH), **extra, **kwargs)


@pytest.mark.parametrize("kind", ["sac", "td3", "ddpg"])
def test_every_torchrl_argument_is_taken_with_torchrl_default(kind):
    ours = inspect.signature(OURS[kind].__init__).parameters
    theirs = inspect.signature(TORCHRL[kind].__init__).parameters
    assert list(theirs) == [p for p in ours if p not in EXTRA[kind]], "TorchRL's arguments, in TorchRL's order"
    for name, param in theirs.items():
        assert ours[name].default == param.default, name
        assert ours[name].kind == param.kind, name
    assert {p: ours[p].default for p in EXTRA[kind]} == EXTRA[kind]


def test_ddpg_takes_torchrl_keyword_names_and_an_actor_without_bounds():
    torch.manual_seed(1)
    actor = Actor(make_deterministic_actor(OBS, box(), WIDTH).module, in_keys=["observation"])  # no spec
    loss = DDPGLoss(actor_network=actor, value_network=make_qvalue(OBS, ACT, WIDTH), delay_actor=True)
    SoftUpdate(loss, tau=0.01)
    out = loss(make_batch(16))
    assert {"loss_actor", "loss_value"} <= set(out.keys())


@pytest.mark.parametrize("kind", ["sac", "td3", "ddpg"])
@pytest.mark.parametrize("estimator", [ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda])
def test_make_value_estimator_takes_torchrl_estimators(kind, estimator):
    loss = _build(kind)
    SoftUpdate(loss, tau=0.01)
    hyper = {"lmbda": 0.9} if estimator is ValueEstimators.TDLambda else {}
    loss.make_value_estimator(estimator, gamma=0.0 if estimator is ValueEstimators.TD0 else GAMMA, **hyper)
    batch = make_batch(32, terminated=torch.zeros(32, 1, dtype=torch.bool))
    if estimator is not ValueEstimators.TD0:  # returns over trajectories: [B, T] batches
        batch = batch.reshape(4, 8)
    out = loss(batch)
    assert all(torch.isfinite(v).all() for k, v in out.items() if k.startswith("loss_"))
    if estimator is ValueEstimators.TD0:  # γ = 0: the target is the reward, on the matmul path too
        assert loss.takes_fast_path(batch)
        torch.testing.assert_close(out["q_target"], batch["next", "reward"].mean())


def test_gamma_given_to_the_constructor_is_the_td0_discount():
    loss = _build("ddpg", gamma=0.5)
    assert type(loss.value_estimator) is trl.value.TD0Estimator
    assert loss.value_estimator.gamma.item() == 0.5


@pytest.mark.parametrize("kind", ["sac", "td3", "ddpg"])
def test_custom_keys_are_read_and_a_missing_one_is_named(kind):
    loss = _build(kind)
    SoftUpdate(loss, tau=0.01)
    loss.set_keys(reward="rew", done="end", terminated="stop")
    batch = make_batch(16)
    for old, new in (("reward", "rew"), ("done", "end"), ("terminated", "stop")):
        batch.rename_key_(("next", old), ("next", new))
    assert loss.takes_fast_path(batch)
    loss(batch)
    loss._checked = False  # the check runs once; run it again on a batch without the reward
    with pytest.raises(BatchError, match=r"\('next', 'rew'\)"):
        loss(batch.exclude(("next", "rew")))


@pytest.mark.parametrize("kind", ["sac", "td3", "ddpg"])
@pytest.mark.parametrize("updater", [SoftUpdate, HardUpdate])
def test_a_target_updater_built_after_the_first_update(kind, updater):
    """TorchRL's updaters refuse targets that are part of a graph: the first forward must not leave
    the target leaves requiring grad."""
    loss = _build(kind, **({"delay_actor": True} if kind == "ddpg" else {}))
    batch = make_batch(16)
    out = loss(batch)
    sum(v for k, v in out.items() if k.startswith("loss_") and v.requires_grad).backward()
    kwargs = {"tau": 0.5} if updater is SoftUpdate else {"value_network_update_interval": 1}
    target_updater = updater(loss, **kwargs)
    critic = "value_network_params" if kind == "ddpg" else "qvalue_network_params"
    perturb(loss, critic)
    target = getattr(loss, "target_" + critic)
    before = target.clone()
    for _ in range(2):  # HardUpdate copies at its interval's second step
        target_updater.step()
    assert any(not torch.equal(before.get(k), target.get(k)) for k in before.keys(True, True))


def test_td3_returns_the_actor_term_at_every_call_unless_delayed():
    loss = _build("td3")
    SoftUpdate(loss, tau=0.01)
    assert all("loss_actor" in loss(make_batch(8)).keys() for _ in range(3))


@pytest.mark.parametrize("kind", ["sac", "sac_v1", "td3", "ddpg"])
def test_prioritized_replay_gets_td_errors_and_its_weights_count(kind):
    v1 = {"paper_v1": True, "value_network": make_value(OBS, WIDTH)} if kind == "sac_v1" else {}
    loss = _build("sac" if v1 else kind, loss_function="l2", **v1)
    SoftUpdate(loss, tau=0.01)
    rb = TensorDictPrioritizedReplayBuffer(alpha=0.7, beta=0.5, storage=LazyTensorStorage(64), batch_size=32)
    rb.extend(make_batch(64))
    batch = rb.sample()
    assert "priority_weight" in batch.keys()
    before = rb._sampler._sum_tree.query(0, 64)
    out = loss(batch)
    rb.update_tensordict_priority(batch)
    assert rb._sampler._sum_tree.query(0, 64) != before, "the priorities moved to the td errors"
    # the weighted mean: a zero weight drops a row from the critic's term
    critic = "loss_value" if kind == "ddpg" else "loss_qvalue"
    weighted = batch.clone()
    weighted["priority_weight"] = torch.zeros(32)
    weighted["priority_weight"][:4] = 1.0
    torch.manual_seed(3)
    first_four = loss(batch[:4].exclude("priority_weight"))[critic]
    torch.manual_seed(3)
    masked = loss(weighted)[critic]
    if kind == "ddpg":  # no draw: exactly the first four rows' mean
        torch.testing.assert_close(masked, first_four)
    assert not torch.isclose(masked, out[critic])


def test_n_step_batches_bootstrap_with_gamma_to_the_n():
    loss = _build("ddpg", delay_actor=True, gamma=GAMMA)
    SoftUpdate(loss, tau=0.01)
    batch = make_batch(32, terminated=torch.zeros(32, 1, dtype=torch.bool))
    reward = batch["next", "reward"].squeeze(-1)
    one = loss(batch.clone())["target_value"] - reward
    for n in (2, 3):
        steps = batch.clone()
        steps["steps_to_next_obs"] = torch.full((32, 1), n)
        n_step = loss(steps)["target_value"] - reward
        torch.testing.assert_close(n_step, GAMMA ** (n - 1) * one)


def test_ddpg_trains_the_users_critic_and_keeps_its_weights():
    torch.manual_seed(4)
    actor, critic = make_deterministic_actor(OBS, box(), WIDTH), make_qvalue(OBS, ACT, WIDTH)
    weights = {k: v.detach().clone() for k, v in critic.named_parameters()}
    loss = DDPGLoss(actor, critic, delay_actor=True)
    SoftUpdate(loss, tau=0.01)
    for name, value in critic.named_parameters():
        torch.testing.assert_close(value.detach(), weights[name], rtol=0, atol=0)  # not re-sampled
    opt = torch.optim.SGD(loss.parameters(), lr=0.1)
    out = loss(make_batch(32))
    (out["loss_value"] + out["loss_actor"]).backward()
    opt.step()
    trained = dict(critic.named_parameters())
    assert any(not torch.equal(trained[name].detach(), weights[name]) for name in weights), "the user's module trained"


@pytest.mark.parametrize("kind", ["sac", "td3", "ddpg"])
def test_checkpoints_cross_load_with_torchrls_losses(kind):
    ours = _build(kind, gamma=GAMMA)
    spec = box()
    torch.manual_seed(5)
    actor = make_tanh_normal_actor(OBS, spec, WIDTH) if kind == "sac" else make_deterministic_actor(OBS, spec, WIDTH)
    theirs = TORCHRL[kind](actor, make_qvalue(OBS, ACT, WIDTH), **({"action_spec": spec} if kind != "ddpg" else {}))
    theirs.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    ours(make_batch(8))  # SAC registers its target entropy at the first call
    theirs(make_batch(8))
    theirs.load_state_dict(ours.state_dict())  # strict: the same names, shapes and buffers
    for key, value in ours.state_dict().items():
        torch.testing.assert_close(theirs.state_dict()[key], value)
    perturb(theirs, "qvalue_network_params" if kind != "ddpg" else "value_network_params")
    ours.load_state_dict(theirs.state_dict())
    for key, value in theirs.state_dict().items():
        torch.testing.assert_close(ours.state_dict()[key], value)


def test_td3_policy_phase_is_the_one_entry_torchrl_lacks():
    delayed = _build("td3", policy_delay=2, gamma=GAMMA)
    plain = _build("td3", gamma=GAMMA)
    theirs = trl.TD3Loss(make_deterministic_actor(OBS, box(), WIDTH), make_qvalue(OBS, ACT, WIDTH), action_spec=box())
    theirs.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    assert set(delayed.state_dict()) - set(plain.state_dict()) == {"policy_phase"}
    assert set(plain.state_dict()) == set(theirs.state_dict())


def test_a_loss_built_with_a_list_of_critics():
    torch.manual_seed(6)
    critics = [make_qvalue(OBS, ACT, WIDTH) for _ in range(2)]
    loss = SACLoss(make_tanh_normal_actor(OBS, box(), WIDTH), critics, num_qvalue_nets=2, gamma=GAMMA)
    SoftUpdate(loss, tau=0.01)
    w0 = critics[1].module.net[0].weight.detach()
    torch.testing.assert_close(loss.qvalue_network_params["module", "net", "0", "weight"][1], w0)
    batch = make_batch(16)
    assert loss.takes_fast_path(batch)
    assert torch.isfinite(loss(batch)["loss_qvalue"])


def test_kwargs_call_returns_torchrls_out_keys():
    """``loss(observation=..., ...)`` (tensordict's dispatch) gives TorchRL's out_keys, in order."""
    loss = _build("td3", gamma=GAMMA)
    SoftUpdate(loss, tau=0.01)
    batch = make_batch(16)
    kwargs = {"observation": batch["observation"], "action": batch["action"],
              **{f"next_{k}": batch["next", k] for k in ("observation", "reward", "done", "terminated")}}
    torch.manual_seed(7)
    values = loss(**kwargs)
    assert len(values) == len(loss.out_keys) == 6
    torch.manual_seed(7)
    assert torch.equal(values[loss.out_keys.index("loss_qvalue")], loss(batch)["loss_qvalue"])


def test_a_checkpoint_of_another_loss_layout_is_refused_in_one_line():
    """A learner state whose loss entries have other names (another loss, or our losses before
    they took TorchRL's names) stops a resume in one line, naming what differs."""
    from pipeline.config import ConfigError
    from pipeline.learner import Learner

    learner = Learner(_build("sac", gamma=GAMMA), lr=1e-3, tau=0.01, device=torch.device("cpu"))
    learner.update(make_batch(16))
    state = copy.deepcopy(learner.state_dict())
    state["loss"]["action_low"] = state["loss"].pop("alpha_init")
    with pytest.raises(ConfigError, match=r"lacks alpha_init; it has extra action_low") as err:
        Learner(_build("sac", gamma=GAMMA), lr=1e-3, tau=0.01, device=torch.device("cpu")).load_state_dict(state)
    assert "\n" not in str(err.value)
    state = copy.deepcopy(learner.state_dict())
    key = "qvalue_network_params.module.net.0.weight"
    state["loss"][key] = state["loss"][key][..., :1]
    with pytest.raises(ConfigError, match=r"qvalue_network_params.module.net.0.weight has shape \(2, 32, 1\)"):
        Learner(_build("sac", gamma=GAMMA), lr=1e-3, tau=0.01, device=torch.device("cpu")).load_state_dict(state)


def test_tensordict_params_load_a_tensor_of_another_shape_silently():
    """Why the learner compares shapes before it loads: TorchRL's losses hold their weights in
    TensorDictParams, whose load broadcasts a [2, 32, 1] tensor into the [2, 32, 5] weight."""
    loss = _build("sac", gamma=GAMMA)
    state = loss.state_dict()
    key = "qvalue_network_params.module.net.0.weight"
    state[key] = state[key][:, :, :1].clone()
    loss.load_state_dict(state)  # no error
    weight = loss.qvalue_network_params["module", "net", "0", "weight"]
    assert weight.shape == (2, 32, 5) and torch.equal(weight[..., 4], state[key][..., 0])


def test_td3_takes_bounds_as_its_action_spec():
    torch.manual_seed(8)
    spec = box()
    actor, q = make_deterministic_actor(OBS, spec, WIDTH), make_qvalue(OBS, ACT, WIDTH)
    by_spec = TD3Loss(copy.deepcopy(actor), copy.deepcopy(q), action_spec=spec, gamma=GAMMA)
    by_bounds = TD3Loss(copy.deepcopy(actor), copy.deepcopy(q), bounds=(-torch.ones(ACT), torch.ones(ACT)), gamma=GAMMA)
    by_bounds.load_state_dict(by_spec.state_dict())
    for loss in (by_spec, by_bounds):
        SoftUpdate(loss, tau=0.01)
    batch = make_batch(32)
    outs = []
    for loss in (by_spec, by_bounds):
        torch.manual_seed(9)
        outs.append(loss(batch.clone()))
    torch.testing.assert_close(outs[0]["loss_qvalue"], outs[1]["loss_qvalue"])
    with pytest.raises(ValueError, match="but not both"):
        TD3Loss(actor, q, action_spec=spec, bounds=(-1.0, 1.0))


@pytest.mark.parametrize(
    "algo, expected",
    [
        ("sac", {"loss_function": "l2"}),
        ("sac_v1", {"loss_function": "l2", "paper_v1": True, "delay_qvalue": False}),
        ("td3", {"loss_function": "l2", "policy_delay": 2, "relative_noise": True}),
        ("ddpg", {"loss_function": "l2", "delay_actor": True}),
    ],
)
def test_the_configs_set_the_papers_settings_explicitly(algo, expected):
    from collectors.envs import inspect_env
    from pipeline.builder import make_loss
    from pipeline.config import compose

    loss = make_loss(compose([f"algo={algo}"]), inspect_env("Pendulum-v1"))
    for name, value in expected.items():
        assert getattr(loss, name) == value, name
    assert loss.value_estimator.gamma.item() == pytest.approx(0.99)
