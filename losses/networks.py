"""Network builders: the actors and critics of the SAC and TD3 papers.

Every builder returns a TorchRL ``TensorDictModule`` reading and writing the standard keys, so the
modules plug into our losses and into ``torchrl.objectives`` alike.
"""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhNormal, ValueOperator


def mlp(in_features: int, out_features: int, width: int = 256, depth: int = 2) -> nn.Module:
    """``depth`` hidden layers of ``width`` ReLU units (the papers' 256 × 2)."""
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=[width] * depth,
        activation_class=nn.ReLU,
    )


def _action_dim(action_spec: Bounded) -> int:
    if not isinstance(action_spec, Bounded):
        raise TypeError(f"action_spec must be a Bounded (Box) spec, got {type(action_spec).__name__}")
    return int(action_spec.shape[-1])


class ClampedLogSigma(nn.Module):
    """(μ, log σ) → (μ, σ) with log σ clamped to [low, high] before exp, as the SAC paper's code
    (and SB3's and Tianshou's, at [−20, 2]) bound the policy's spread: a σ with no upper bound can
    meet the entropy term by widening u until tanh saturates."""

    def __init__(self, low: float, high: float):
        super().__init__()
        self.low, self.high = float(low), float(high)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, log_sigma = x.chunk(2, dim=-1)
        return loc, log_sigma.clamp(self.low, self.high).exp()


def make_tanh_normal_actor(
    obs_dim: int,
    action_spec: Bounded,
    width: int = 256,
    depth: int = 2,
    log_sigma_bounds: tuple[float, float] | None = None,
) -> ProbabilisticActor:
    """SAC's policy π_θ(a|s): a Gaussian over u, squashed by tanh into the action bounds.

    The network outputs (μ, log σ). By default ``NormalParamExtractor`` maps log σ to a positive
    scale with TorchRL's biased softplus (σ > 0.01, no upper bound); ``log_sigma_bounds`` clamps
    log σ to [low, high] instead (``ClampedLogSigma``). Either holds no parameters, so a checkpoint
    loads into both.
    ``rsample_and_log_prob`` on the distribution scores the pre-tanh u, so log π stays exact when
    tanh saturates (the Jacobian correction of Haarnoja et al. 2018, appendix C).
    """
    act_dim = _action_dim(action_spec)
    if log_sigma_bounds is None:
        scale = NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4)
    else:
        scale = ClampedLogSigma(*log_sigma_bounds)
    net = nn.Sequential(mlp(obs_dim, 2 * act_dim, width, depth), scale)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )


class _ScaleToBounds(nn.Module):
    """tanh into [low, high]: the deterministic actor μ_θ(s) of DDPG and TD3."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("loc", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.loc + self.half_range * torch.tanh(x)


def make_deterministic_actor(
    obs_dim: int, action_spec: Bounded, width: int = 256, depth: int = 2
) -> Actor:
    """μ_θ(s) for DDPG and TD3, bounded by the action spec."""
    act_dim = _action_dim(action_spec)
    low, high = action_spec.space.low, action_spec.space.high
    net = nn.Sequential(mlp(obs_dim, act_dim, width, depth), _ScaleToBounds(low, high))
    return Actor(net, in_keys=["observation"], out_keys=["action"], spec=action_spec)


class DeterministicPolicy(nn.Module):
    """The deterministic action of an actor of ``make_tanh_normal_actor`` (tanh of the mean, in
    the bounds) or ``make_deterministic_actor`` (μ(s)), as a plain tensor-in, tensor-out module.

    This is what an exporter traces: no TensorDict, no distribution, no exploration mode. It
    shares the actor's parameters, so it acts as the actor does under
    ``ExplorationType.DETERMINISTIC``, to float rounding (TorchRL's tanh clamps at 1 − 1e-7).
    """

    def __init__(self, actor: TensorDictModule):
        super().__init__()
        if isinstance(actor, ProbabilisticActor) and actor.module[-1].distribution_class is TanhNormal:
            spec = actor.spec["action"]
            self.net = actor.module[0].module
            self.bounds = _ScaleToBounds(spec.space.low, spec.space.high)
        elif isinstance(actor, Actor) and isinstance(actor.module[-1], _ScaleToBounds):
            self.net, self.bounds = actor.module, None
        else:
            raise TypeError(f"{type(actor).__name__} is not an actor of make_tanh_normal_actor or make_deterministic_actor")

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if self.bounds is None:
            return self.net(observation)
        loc, _scale = self.net(observation)
        return self.bounds(loc)


class StateAction(nn.Module):
    """Q(s, a) with (s, a) concatenated, as in the papers."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observation, action], dim=-1))


def make_qvalue(obs_dim: int, act_dim: int, width: int = 256, depth: int = 2) -> ValueOperator:
    """One critic Q_φ(s, a); the losses stack it into the twin (or ensemble) critics."""
    return ValueOperator(
        StateAction(mlp(obs_dim + act_dim, 1, width, depth)),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )


def make_value(obs_dim: int, width: int = 256, depth: int = 2) -> ValueOperator:
    """SAC v1's state value V_ψ(s)."""
    return ValueOperator(mlp(obs_dim, 1, width, depth), in_keys=["observation"], out_keys=["state_value"])
