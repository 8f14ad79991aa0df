"""Soft Actor-Critic: v2 (twin critics, learned temperature) and v1 (with a value network V_ψ)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torch import Tensor
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal
from torchrl.modules.distributions.utils import rsample_and_log_prob

from losses.common import ActorCriticLoss, LinearChain, stats

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def tanh_normal_rsample(loc: Tensor, scale: Tensor, low: Tensor, high: Tensor) -> tuple[Tensor, Tensor]:
    """Reparameterized a = m + h tanh(u), u = μ + σ ε, with log π(a) by change of variables.

    log π(a) = Σ_d [log N(u_d; μ_d, σ_d) − log h_d − log(1 − tanh² u_d)], where the Jacobian term
    is computed as 2 (log 2 − u − softplus(−2u)): exact and finite for any |u|, unlike inverting a
    saturated tanh. m and h are the centre and half-range of the action bounds.
    """
    u = loc + scale * torch.randn_like(loc)
    half_range = (high - low) / 2
    action = (high + low) / 2 + half_range * torch.tanh(u)
    log_normal = -0.5 * ((u - loc) / scale).pow(2) - scale.log() - _HALF_LOG_2PI
    log_jacobian = half_range.log() + 2 * (math.log(2.0) - u - F.softplus(-2 * u))
    return action, (log_normal - log_jacobian).sum(-1)


def tanh_normal_net(actor: TensorDictModule) -> TensorDictModule | None:
    """The (loc, scale) network of the standard TorchRL actor, TensorDictModule → TanhNormal(low,
    high), which the loss and the workers' policy sample with plain tensors; None otherwise."""
    modules = getattr(actor, "module", None)
    if not isinstance(modules, torch.nn.ModuleList) or len(modules) != 2:
        return None
    net, head = modules
    if (
        getattr(head, "distribution_class", None) is not TanhNormal
        or set(head.distribution_kwargs) - {"low", "high"}
        or list(head.in_keys) != ["loc", "scale"]
        or type(net) is not TensorDictModule
        or list(net.out_keys) != ["loc", "scale"]
    ):
        return None
    return net


def _fast_head(actor: TensorDictModule) -> LinearChain | None:
    """An MLP (loc, scale) network runs on plain matmuls (2.5 → 0.3 ms a call here); any other
    actor goes through its distribution."""
    net = tanh_normal_net(actor)
    return None if net is None else LinearChain.of(net.module, ("module", "0", "module"), len(net.in_keys))


class SACLoss(ActorCriticLoss):
    """SAC (Haarnoja et al. 2018, 2019) as a TorchRL ``LossModule``.

    Returns ``loss_qvalue`` (twin soft-Bellman regression), ``loss_actor``
    (α log π(a|s) − min_i Q_i(s, a), a reparameterized), ``loss_alpha`` (−log α (log π + H₀),
    without a gradient when α is fixed) and, for v1, ``loss_value``; plus diagnostics. Each term's gradient
    reaches only its own parameters, so the learner may sum them and step once.

    v2 (``value_network=None``): y = r + γ(1−d)(min_i Q⁻_i(s', a') − α log π(a'|s')), a' ~ π(·|s').
    v1 (a ``value_network``): y = r + γ(1−d) V⁻(s'), and V_ψ(s) regresses onto
    min_i Q_i(s, a) − α log π(a|s); only V has a target network (the 2018 paper).
    """

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule,
        value_network: TensorDictModule | None = None,
        *,
        num_qvalue_nets: int = 2,
        gamma: float = 0.99,
        alpha_init: float = 1.0,
        fixed_alpha: bool = False,
        target_entropy: float | str = "auto",
        action_spec: Bounded | None = None,
    ):
        super().__init__()
        if alpha_init <= 0:
            raise ValueError(f"alpha_init must be > 0, got {alpha_init}")
        self.gamma = gamma
        self._init_bounds(actor_network, action_spec)
        self.convert_to_functional(actor_network, "actor_network", create_target_params=False)
        self._head = _fast_head(actor_network)
        self.version = 1 if value_network is not None else 2
        self._init_critics(qvalue_network, num_qvalue_nets, target=self.version == 2)
        if value_network is not None:
            self.convert_to_functional(value_network, "value_network", create_target_params=True)
        log_alpha = torch.tensor(math.log(alpha_init))
        if fixed_alpha:
            self.register_buffer("log_alpha", log_alpha)
        else:
            self.log_alpha = torch.nn.Parameter(log_alpha)
        if target_entropy == "auto":
            target_entropy = -float(self.action_spec.shape[-1])
        self.register_buffer("target_entropy", torch.tensor(float(target_entropy)))

    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.detach().exp()

    def sample(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """a = tanh(μ + σ ε) with its log π(a|s), scored on the pre-tanh sample."""
        if self._head is None:
            with set_exploration_type(ExplorationType.RANDOM), self.actor_network_params.to_module(
                self.actor_network
            ):
                return rsample_and_log_prob(self.actor_network.get_dist(td))
        in_keys = self.actor_network.module[0].in_keys
        loc, scale = self._head(self.actor_network_params, *(td.get(k) for k in in_keys))
        return tanh_normal_rsample(loc, scale, self.action_low, self.action_high)

    def policy_action(self, td: TensorDictBase) -> Tensor:
        return self.sample(td)[0]

    def forward(self, batch: TensorDictBase) -> TensorDict:
        self.check_batch(batch, self.action_spec.shape[-1])
        obs = batch.select(*self.actor_network.in_keys)
        alpha = self.alpha
        with torch.no_grad():
            if self.version == 2:
                next_action, next_log_prob = self.sample(batch.get("next").select(*self.actor_network.in_keys))
                q_next = self.q_values(
                    self.target_qvalue_network_params, batch.get("next"), next_action
                ).min(0).values
                next_value = q_next - alpha * next_log_prob
            else:
                next_value = self._state_value(self.target_value_network_params, batch.get("next"))
            q_target = self.td_target(batch, next_value)
        q = self.q_values(self.qvalue_network_params, batch, batch.get("action"))
        loss_qvalue = (q - q_target).pow(2).mean(-1).sum(0)

        action, log_prob = self.sample(obs)
        q_pi = self.q_values(self.qvalue_network_params, batch, action, detach=True).min(0).values
        loss_actor = (alpha * log_prob - q_pi).mean()
        loss_alpha = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()

        out = TensorDict(
            loss_qvalue=loss_qvalue, loss_actor=loss_actor, loss_alpha=loss_alpha, batch_size=[]
        )
        if self.version == 1:
            v = self._state_value(self.value_network_params, batch)
            v_target = (q_pi - alpha * log_prob).detach()
            out["loss_value"] = (v - v_target).pow(2).mean()
        return out.update(
            stats(
                alpha=alpha,
                entropy=-log_prob.mean(),
                q_value=q.mean(),
                q_target=q_target.mean(),
                log_prob=log_prob.mean(),
            )
        )

    def _state_value(self, params: TensorDictBase, td: TensorDictBase) -> Tensor:
        with params.to_module(self.value_network):
            out = self.value_network(td.select(*self.value_network.in_keys))
        return out.get(self.value_network.out_keys[-1]).squeeze(-1)
