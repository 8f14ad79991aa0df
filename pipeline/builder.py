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
    make_deterministic_actor,
    make_qvalue,
    make_tanh_normal_actor,
    make_value,
)
from pipeline.algos import ALGORITHMS
from pipeline.config import ConfigError, TrainConfig, load_loss_class
from pipeline.learner import Learner, build_loss


def make_loss(cfg: TrainConfig, info: EnvInfo) -> LossModule:
    """Networks sized from the env; ``cfg.loss`` swaps in a custom LossModule class."""
    a = cfg.algo
    algorithm = ALGORITHMS[a.name]
    stochastic = algorithm.stochastic
    net = {"width": a.width, "depth": a.depth}
    act_dim = info.action_spec.shape[-1]
    if stochastic:
        actor = make_tanh_normal_actor(info.obs_dim, info.action_spec, **net)
    else:
        actor = make_deterministic_actor(info.obs_dim, info.action_spec, **net)
    qvalue = make_qvalue(info.obs_dim, act_dim, **net)
    cls = load_loss_class(cfg.loss) if cfg.loss else algorithm.loss_class()
    value = make_value(info.obs_dim, **net) if algorithm.value_network or _needs_value(cls) else None
    kwargs = {"gamma": a.gamma, "action_spec": info.action_spec, "loss_function": a.loss_function}
    kwargs.update(algorithm.paper_settings if not cfg.loss else {})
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
    stochastic = ALGORITHMS[cfg.algo.name].stochastic
    actor = copy.deepcopy(learner.loss.actor_network)
    template = exploration_policy(
        actor, info.action_spec, stochastic, cfg.algo.exploration_noise, cfg.algo.ou_noise
    )
    return learner.worker_policy(template)
