"""One builder for every launcher: the loss, its learner and the workers' exploration policy."""

from __future__ import annotations

import copy
import inspect

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule

from collectors.envs import EnvInfo
from collectors.errors import described
from collectors.publication import load_actor
from losses import make_value
from pipeline.algos import ALGORITHMS
from pipeline.config import ConfigError, TrainConfig, load_loss_class
from pipeline.learner import Learner, build_loss


def make_loss(cfg: TrainConfig, info: EnvInfo) -> LossModule:
    """The algorithm's networks, sized from the env, and its loss; ``cfg.loss`` swaps in a custom
    LossModule class over the same networks."""
    a = cfg.algo
    algorithm = ALGORITHMS[a.name]
    actor, qvalue, value = algorithm.networks(a, info)
    cls = load_loss_class(cfg.loss) if cfg.loss else algorithm.loss_class()
    if value is None and _needs_value(cls):
        value = make_value(info.obs_dim, a.width, a.depth)
    kwargs = {"action_spec": info.action_spec, **algorithm.loss_kwargs(a)}
    kwargs.update(algorithm.paper_settings if not cfg.loss else {})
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
    """The exploration policy the workers run: a CPU copy of the actor, never the live one,
    loaded with the learner's current weights (a deep copy of a module on a GPU may not hold
    them: the loss trains its own parameters)."""
    actor = copy.deepcopy(learner.loss.actor_network)
    template = ALGORITHMS[cfg.algo.name].exploration(actor, info.action_spec, cfg.algo).cpu()
    load_actor(actor, learner.loss.actor_network_params)  # moved to the CPU with the template
    return template
