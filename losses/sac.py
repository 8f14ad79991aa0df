"""Soft Actor-Critic: v2 (twin critics, learned temperature) and v1 (with a value network V_ψ)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from torch import Tensor
from torchrl.data import TensorSpec
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal
from torchrl.objectives import SACLoss as TorchRLSACLoss
from torchrl.objectives.sac import compute_rsample_log_prob
from torchrl.objectives.utils import distance_loss

from losses.common import FastPath, LinearChain, stats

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


class SACLoss(FastPath, TorchRLSACLoss):
    """TorchRL's ``SACLoss`` (Haarnoja et al. 2018, 2019), with its arguments, keys and defaults,
    on plain matmuls where the networks are MLPs.

    v2 (``value_network=None``): y = r + γ(1−d)(min_i Q⁻_i(s', a') − α log π(a'|s')), a' ~ π(·|s');
    ``loss_actor`` = α log π(a|s) − min_i Q_i(s, a), a reparameterized; ``loss_alpha`` =
    −log α (log π + H₀). v1 (a ``value_network``): y = r + γ(1−d) V⁻(s'), and V_ψ(s) regresses
    onto min_i Q_i(s, a) − α log π(a|s). Each term's gradient reaches only its own parameters.

    Args:
        actor_network, qvalue_network, value_network: and every keyword up to
            ``scalar_output_mode``: ``torchrl.objectives.SACLoss``'s, with its defaults.
        gamma: the discount of the TD0 target, as ``make_value_estimator(TD0, gamma=...)``.
        paper_v1: SAC v1 as Haarnoja et al. 2018 (eq. 5-7) train it: every critic regresses
            onto the whole batch. TorchRL's v1 gives critic i the i-th chunk of the batch. With
            ``delay_qvalue=False`` and ``delay_actor=False`` V's target uses the online critics
            and actor, as in the paper.

    The matmul path (MLP critic, v2, TD0 target, a flat batch, reduction "mean" or "sum") also
    returns ``q_value`` and ``q_target``, the batch means of Q and y.
    """

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        value_network: TensorDictModule | None = None,
        *,
        num_qvalue_nets: int = 2,
        loss_function: str = "smooth_l1",
        alpha_init: float = 1.0,
        min_alpha: float | None = None,
        max_alpha: float | None = None,
        action_spec: TensorSpec | None = None,
        fixed_alpha: bool = False,
        target_entropy: str | float = "auto",
        delay_actor: bool = False,
        delay_qvalue: bool = True,
        delay_value: bool = True,
        gamma: float | None = None,
        priority_key: str | None = None,
        separate_losses: bool = False,
        reduction: str | None = None,
        skip_done_states: bool = False,
        deactivate_vmap: bool = False,
        use_prioritized_weights: str | bool = "auto",
        scalar_output_mode: str | None = None,
        paper_v1: bool = False,
    ) -> None:
        if alpha_init <= 0:
            raise ValueError(f"alpha_init must be > 0, got {alpha_init}")
        if num_qvalue_nets < 1:
            raise ValueError(f"num_qvalue_nets must be >= 1, got {num_qvalue_nets}")
        if paper_v1 and value_network is None:
            raise ValueError("paper_v1=True is SAC v1: pass a value_network")
        super().__init__(
            actor_network,
            qvalue_network,
            value_network,
            num_qvalue_nets=num_qvalue_nets,
            loss_function=loss_function,
            alpha_init=alpha_init,
            min_alpha=min_alpha,
            max_alpha=max_alpha,
            action_spec=action_spec,
            fixed_alpha=fixed_alpha,
            target_entropy=target_entropy,
            delay_actor=delay_actor,
            delay_qvalue=delay_qvalue,
            delay_value=delay_value,
            priority_key=priority_key,
            separate_losses=separate_losses,
            reduction=reduction,
            skip_done_states=skip_done_states,
            deactivate_vmap=deactivate_vmap,
            use_prioritized_weights=use_prioritized_weights,
            scalar_output_mode=scalar_output_mode,
        )
        self.paper_v1 = paper_v1
        self.init_fast_path("qvalue_network", separate_losses, gamma)
        self._head = None
        net = tanh_normal_net(self.actor_network)
        if net is not None and not separate_losses:
            self._head = LinearChain.of(net.module, ("module", "0", "module"), len(net.in_keys))
        if self._head is not None:
            kwargs = self.actor_network.module[1].distribution_kwargs
            # TanhNormal's own defaults where the actor gives no bounds; not in the state_dict, so
            # that an offpolicy checkpoint loads into TorchRL's SACLoss, and back
            for name, key, default in (("_tanh_low", "low", -1.0), ("_tanh_high", "high", 1.0)):
                bound = torch.as_tensor(kwargs.get(key, default), dtype=torch.get_default_dtype())
                self.register_buffer(name, bound.clone().to(self.log_alpha.device), persistent=False)

    def sample(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """a ~ π(·|s), reparameterized, with log π(a|s): on matmuls for an MLP (loc, scale)
        network, else through the actor's distribution, as TorchRL samples it."""
        if self._head is None:
            with set_exploration_type(ExplorationType.RANDOM), self.actor_network_params.to_module(
                self.actor_network, preserve_module_state=False
            ):
                # on a shallow copy: the batch does not receive the actor's intermediate outputs
                return compute_rsample_log_prob(self.actor_network.get_dist(td.copy()))
        in_keys = self.actor_network.module[0].in_keys
        loc, scale = self._head(self.actor_network_params, *(td.get(k) for k in in_keys))
        return tanh_normal_rsample(loc, scale, self._tanh_low, self._tanh_high)

    def policy_action(self, td: TensorDictBase) -> Tensor:
        return self.sample(td)[0]

    def takes_fast_path(self, batch: TensorDictBase) -> bool:
        return self._version == 2 and not self.skip_done_states and super().takes_fast_path(batch)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.check_batch(tensordict)
        if not self.takes_fast_path(tensordict):
            return super().forward(tensordict)
        alpha = self._alpha
        # The draws in TorchRL's order: a' ~ π(·|s') for the target, then a ~ π(·|s).
        with torch.no_grad():
            next_td = tensordict.get("next")
            next_action, next_log_prob = self.sample(next_td)
            q_next = self.q_values(self.critic_params(target=True), next_td, next_action, detach=True)
            q_target = self.td_target(tensordict, (q_next - alpha * next_log_prob).min(0).values)
        q = self.q_values(self.critic_params(), tensordict, tensordict.get(self.action_key))
        loss_qvalue = distance_loss(q, q_target.expand_as(q), loss_function=self.loss_function).sum(0)
        tensordict.set(self.tensor_keys.priority, (q.detach() - q_target).abs().max(0).values)

        action, log_prob = self.sample(tensordict)
        q_pi = self.q_values(self.critic_params(), tensordict, action, detach=True).min(0).values
        loss_actor = alpha * log_prob - q_pi
        log_prob = log_prob.detach()
        out = TensorDict(
            loss_actor=self.reduce(loss_actor, tensordict),
            loss_qvalue=self.reduce(loss_qvalue, tensordict),
            loss_alpha=self.reduce(self._alpha_loss(log_prob), tensordict),
            batch_size=[],
        )
        return out.update(stats(alpha=alpha, entropy=-log_prob.mean(), q_value=q.mean(), q_target=q_target.mean()))

    def qvalue_v1_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        if not self.paper_v1:
            return super().qvalue_v1_loss(tensordict)
        # J_Q of Haarnoja et al. 2018 for each critic, on the whole batch: y = r + γ(1−d) V⁻(s').
        target_params = self._cached_target_params_actor_value
        with set_exploration_type(self.deterministic_sampling_mode):
            q_target = self.value_estimator.value_estimate(tensordict, target_params=target_params).squeeze(-1)
        td_q = self._vmap_qnetworkN0(
            tensordict.select(*self.qvalue_network.in_keys, strict=False), self.qvalue_network_params
        )
        q = td_q.get(self.tensor_keys.state_action_value).squeeze(-1)
        loss_qvalue = distance_loss(q, q_target.expand_as(q), loss_function=self.loss_function).sum(0)
        return self.reduce(loss_qvalue, tensordict), {"td_error": (q - q_target).detach().abs().max(0).values}
