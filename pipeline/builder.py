"""One builder for every launcher: the loss, its learner and the workers' exploration policy."""

from __future__ import annotations

import copy
import inspect

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule

from collectors.envs import EnvInfo
from collectors.exploration import exploration_policy
from collectors.guard import described
from losses import (
    DDPGLoss,
    SACLoss,
    TD3Loss,
    make_deterministic_actor,
    make_qvalue,
    make_tanh_normal_actor,
    make_value,
)
from pipeline.config import ConfigError, TrainConfig, load_loss_class
from pipeline.learner import Learner, build_loss


def make_loss(cfg: TrainConfig, info: EnvInfo) -> LossModule:
    """Networks sized from the env; ``cfg.loss`` swaps in a custom LossModule class."""
    a = cfg.algo
    stochastic = a.name in ("sac", "sac_v1")
    net = {"width": a.width, "depth": a.depth}
    act_dim = info.action_spec.shape[-1]
    if stochastic:
        actor = make_tanh_normal_actor(info.obs_dim, info.action_spec, **net)
    else:
        actor = make_deterministic_actor(info.obs_dim, info.action_spec, **net)
    qvalue = make_qvalue(info.obs_dim, act_dim, **net)
    if cfg.loss:
        cls = load_loss_class(cfg.loss)
    else:
        cls = {"sac": SACLoss, "sac_v1": SACLoss, "td3": TD3Loss, "ddpg": DDPGLoss}[a.name]
    value = make_value(info.obs_dim, **net) if a.name == "sac_v1" or _needs_value(cls) else None
    kwargs = {"gamma": a.gamma, "action_spec": info.action_spec, "loss_function": a.loss_function}
    kwargs.update(paper_settings(a.name) if not cfg.loss else {})
    if stochastic:
        kwargs.update(
            num_qvalue_nets=a.num_qvalue_nets,
            alpha_init=a.alpha_init,
            fixed_alpha=a.fixed_alpha,
            target_entropy="auto" if a.target_entropy is None else a.target_entropy,
        )
    elif a.name == "td3":
        kwargs.update(
            num_qvalue_nets=a.num_qvalue_nets,
            policy_delay=a.policy_delay,
            policy_noise=a.policy_noise,
            noise_clip=a.noise_clip,
        )
    if cfg.loss:
        params = inspect.signature(cls.__init__).parameters
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
            unknown = [k for k in cfg.loss_kwargs if k not in params]
            if unknown:
                raise ConfigError(f"loss_kwargs.{unknown[0]}: {cls.__name__} takes no such argument")
        kwargs.update(cfg.loss_kwargs)
    try:
        return build_loss(cls, actor, qvalue, value, **kwargs)
    except Exception as err:  # the class's own check of its arguments, or a network it cannot use
        field = "loss" if cfg.loss else "algo"
        raise ConfigError(
            f"{field}: {cls.__name__} cannot be built from this actor, critic and settings ({described(err)})"
        ) from None


def paper_settings(algo: str) -> dict:
    """Where the papers differ from TorchRL's defaults, the papers' choice, set explicitly: DDPG's
    target actor (Lillicrap et al. 2015), TD3's in-loss policy delay and smoothing noise in
    half-ranges (Fujimoto et al. 2018's code), SAC v1's critics on the whole batch and V's target
    from the online critics and actor (Haarnoja et al. 2018)."""
    return {
        "sac": {},
        "sac_v1": {"paper_v1": True, "delay_qvalue": False, "delay_actor": False},
        "td3": {"relative_noise": True},
        "ddpg": {"delay_actor": True},
    }[algo]


def _needs_value(cls: type) -> bool:
    """A loss that must have a state-value network V(s) beside its Q critic (TorchRL's IQLLoss):
    one is built. DDPG's ``value_network`` is its Q critic."""
    params = inspect.signature(cls.__init__).parameters
    value = params.get("value_network")
    return {"actor_network", "qvalue_network"} <= set(params) and value is not None and value.default is inspect.Parameter.empty


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def make_learner(cfg: TrainConfig, loss: LossModule) -> Learner:
    return Learner(
        loss, lr=cfg.algo.lr, tau=cfg.algo.tau, device=resolve_device(cfg.device), compile=cfg.compile,
        cuda_graphs=cfg.cuda_graphs,
    )


def make_worker_policy(cfg: TrainConfig, info: EnvInfo, learner: Learner) -> TensorDictModuleBase:
    """The exploration policy the workers run: a CPU copy of the actor, never the live one."""
    stochastic = cfg.algo.name in ("sac", "sac_v1")
    actor = copy.deepcopy(learner.loss.actor_network)
    template = exploration_policy(
        actor, info.action_spec, stochastic, cfg.algo.exploration_noise, cfg.algo.ou_noise
    )
    return learner.worker_policy(template)
