"""Deterministic actor-critics: TD3 (Fujimoto et al. 2018) and DDPG (Lillicrap et al. 2015).

Both are TorchRL's classes, with one matmul path between them: DDPG's terms are TD3's with one
critic, no target policy smoothing and an actor term at every call.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from torch import Tensor
from torchrl.data import TensorSpec
from torchrl.objectives import DDPGLoss as TorchRLDDPGLoss
from torchrl.objectives import TD3Loss as TorchRLTD3Loss
from torchrl.objectives.utils import distance_loss

from losses.common import FastPath, stats, torchrl_out_keys


class DeterministicPath(FastPath):
    """The terms of a deterministic actor μ_θ and its critics, on the matmul path.

    ``td_error`` is |Q(s, a) − y|, the largest over the critics: the priority of prioritized
    replay (Schaul et al. 2016) and what SACLoss writes. TorchRL's TD3Loss and DDPGLoss write its
    square, which at alpha 0.6 weighs |δ| by 1.2: prioritized DDPG on Pendulum-v1 fell to −740
    with it against −167 with |δ| (``docs/results/learning-nstep-prioritized-2026-12-18.md``).
    """

    def abs_td_error(self, batch: TensorDictBase, out: TensorDictBase | None = None) -> None:
        """Turn the squared TD errors TorchRL's own forward wrote into |δ|."""
        key = self.tensor_keys.priority
        td_error = batch.get(key).sqrt()  # new tensors: TorchRL's output may share the batch's
        batch.set(key, td_error)
        if out is not None and "td_error" in out.keys():
            out.set("td_error", td_error)

    def policy_action(self, td: TensorDictBase, params: TensorDictBase | None = None) -> Tensor:
        """μ(s) under ``params`` (default: the online actor)."""
        params = self.actor_network_params if params is None else params
        with params.to_module(self.actor_network, preserve_module_state=False):
            return self.actor_network(td.select(*self.actor_network.in_keys, strict=False)).get(self.action_key)

    def deterministic_terms(self, batch: TensorDictBase, actor_step: bool, smoothing: bool) -> dict[str, Tensor]:
        """Q_i(s, a) (``q``, [E, B]), y = r + γ(1−d) min_i Q⁻_i(s', ã') (``q_target``), the critic
        regression summed over critics (``critic_loss``, [B]) and, on an actor step, Q_i(s, μ(s))
        with frozen critics (``q_pi``). ã' = μ⁻(s'), plus clipped noise when ``smoothing``
        (TD3's target policy smoothing), drawn where TorchRL draws it."""
        terms = {}
        if actor_step:
            terms["q_pi"] = self.q_values(self.critic_params(), batch, self.policy_action(batch), detach=True)
        action = batch.get(self.action_key)
        with torch.no_grad():
            next_td = batch.get("next")
            next_action = self.policy_action(next_td, self.target_actor_network_params)
            if smoothing:
                noise = (torch.randn_like(action) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
                next_action = (next_action + noise).clamp(self.min_action, self.max_action)
            q_next = self.q_values(self.critic_params(target=True), next_td, next_action, detach=True).min(0).values
            q_target = self.td_target(batch, q_next)
        q = self.q_values(self.critic_params(), batch, action)
        terms.update(
            q=q,
            q_next=q_next,
            q_target=q_target,
            critic_loss=distance_loss(q, q_target.expand_as(q), loss_function=self.loss_function).sum(0),
        )
        return terms


class TD3Loss(DeterministicPath, TorchRLTD3Loss):
    """TorchRL's ``TD3Loss``, with its arguments, keys and defaults, on plain matmuls where the
    critic is an MLP.

    ``loss_qvalue``: Σ_i (Q_i(s,a) − y)², y = r + γ(1−d) min_i Q⁻_i(s', ã'),
    ã' = clip(μ⁻(s') + clip(ε, −c, c), low, high), ε ~ N(0, σ²); ``loss_actor`` = −Q_1(s, μ(s)).

    Args:
        actor_network, qvalue_network: and TorchRL's keywords: ``torchrl.objectives.TD3Loss``'s,
            with its defaults.
        gamma: the discount of the TD0 target, as ``make_value_estimator(TD0, gamma=...)``.
        policy_delay: ``loss_actor`` only on every ``policy_delay``-th call (Fujimoto et al.
            2018's delayed policy updates, d = 2), so that a learner stepping the actor and the
            targets when ``loss_actor`` is present delays them. TorchRL's TD3Loss returns it at
            every call (``policy_delay=1``) and leaves the delay to the training loop.
        relative_noise: ``policy_noise`` and ``noise_clip`` are fractions of the action
            half-range, as in the paper's code (σ = 0.2 · max_action); TorchRL's are absolute.
    """

    out_keys = torchrl_out_keys(TorchRLTD3Loss)

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        *,
        action_spec: TensorSpec = None,
        bounds: tuple[float] | None = None,
        num_qvalue_nets: int = 2,
        policy_noise: float = 0.2,
        noise_clip: float = 0.5,
        loss_function: str = "smooth_l1",
        delay_actor: bool = True,
        delay_qvalue: bool = True,
        gamma: float | None = None,
        priority_key: str | None = None,
        separate_losses: bool = False,
        reduction: str | None = None,
        deactivate_vmap: bool = False,
        use_prioritized_weights: str | bool = "auto",
        policy_delay: int = 1,
        relative_noise: bool = False,
    ) -> None:
        if policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {policy_delay}")
        if num_qvalue_nets < 1:
            raise ValueError(f"num_qvalue_nets must be >= 1, got {num_qvalue_nets}")
        if policy_noise < 0 or noise_clip < 0:
            raise ValueError(f"policy_noise and noise_clip must be >= 0, got {policy_noise}, {noise_clip}")
        super().__init__(
            actor_network,
            qvalue_network,
            action_spec=action_spec,
            bounds=bounds,
            num_qvalue_nets=num_qvalue_nets,
            policy_noise=policy_noise,
            noise_clip=noise_clip,
            loss_function=loss_function,
            delay_actor=delay_actor,
            delay_qvalue=delay_qvalue,
            priority_key=priority_key,
            separate_losses=separate_losses,
            reduction=reduction,
            deactivate_vmap=deactivate_vmap,
            use_prioritized_weights=use_prioritized_weights,
        )
        self.relative_noise = relative_noise
        if relative_noise:  # per-dimension σ and c, as buffers that follow the loss to its device
            half_range = (self.max_action - self.min_action) / 2
            del self.policy_noise, self.noise_clip
            self.register_buffer("policy_noise", policy_noise * half_range, persistent=False)
            self.register_buffer("noise_clip", noise_clip * half_range, persistent=False)
        self.policy_delay = policy_delay
        # Calls since the last actor term, mod policy_delay: an int that takes policy_delay values,
        # so that torch.compile builds one graph per phase (a growing count recompiled at every call).
        self._phase = 0
        if policy_delay > 1:
            self.register_state_dict_post_hook(_save_phase)
            self.register_load_state_dict_pre_hook(_load_phase)
        self.init_fast_path("qvalue_network", separate_losses, gamma)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._phase = (self._phase + 1) % self.policy_delay
        actor_step = self._phase == 0
        self.check_batch(tensordict)
        if self.takes_fast_path(tensordict):
            terms = self.deterministic_terms(tensordict, actor_step, smoothing=True)
            q, q_target = terms["q"].detach(), terms["q_target"]
            tensordict.set(self.tensor_keys.priority, (q - q_target).abs().max(0).values)
            out = TensorDict(
                loss_qvalue=self.reduce(terms["critic_loss"], tensordict),
                next_state_value=terms["q_next"],
                pred_value=q,
                target_value=q_target,
            )
            if actor_step:
                out["loss_actor"] = self.reduce(-terms["q_pi"][0], tensordict)
                out["state_action_value_actor"] = terms["q_pi"].detach()
            return out.update(stats(q_value=q.mean(), q_target=q_target.mean()))
        if actor_step:
            out = super().forward(tensordict)
            self.abs_td_error(tensordict)
            return out
        loss_qvalue, metadata = self.value_loss(tensordict)
        tensordict.set(self.tensor_keys.priority, metadata.pop("td_error").detach().max(0)[0].sqrt())
        return TensorDict(loss_qvalue=loss_qvalue, **metadata)


def _save_phase(module: TD3Loss, state_dict: dict, prefix: str, local_metadata: dict) -> None:
    state_dict[prefix + "policy_phase"] = torch.tensor(module._phase)


def _load_phase(module: TD3Loss, state_dict: dict, prefix: str, *args) -> None:
    phase = state_dict.pop(prefix + "policy_phase", None)
    if phase is not None:
        module._phase = int(phase) % module.policy_delay


class DDPGLoss(DeterministicPath, TorchRLDDPGLoss):
    """TorchRL's ``DDPGLoss``, with its arguments, keys and defaults, on plain matmuls where the
    critic is an MLP: ``loss_value`` = (Q(s,a) − y)², y = r + γ(1−d) Q⁻(s', μ'(s')), and
    ``loss_actor`` = −Q(s, μ(s)) at every call. μ' is the target actor with
    ``delay_actor=True`` (Lillicrap et al. 2015), the online actor otherwise (TorchRL's default).

    Args:
        actor_network, value_network: and TorchRL's keywords: ``torchrl.objectives.DDPGLoss``'s,
            with its defaults.
        gamma: the discount of the TD0 target, as ``make_value_estimator(TD0, gamma=...)``.
    """

    out_keys = torchrl_out_keys(TorchRLDDPGLoss)

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        loss_function: str = "l2",
        delay_actor: bool = False,
        delay_value: bool = True,
        gamma: float | None = None,
        separate_losses: bool = False,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        super().__init__(
            actor_network,
            value_network,
            loss_function=loss_function,
            delay_actor=delay_actor,
            delay_value=delay_value,
            separate_losses=separate_losses,
            reduction=reduction,
            use_prioritized_weights=use_prioritized_weights,
        )
        self.init_fast_path("value_network", separate_losses, gamma)

    @property
    def action_key(self):
        """DDPG has no action key: the actor's output that the critic reads."""
        actor_out = set(self.actor_network.out_keys)
        return next((k for k in self.value_network.in_keys if k in actor_out), None)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        self.check_batch(tensordict)
        if not self.takes_fast_path(tensordict):
            out = super().forward(tensordict)
            self.abs_td_error(tensordict, out)
            return out
        terms = self.deterministic_terms(tensordict, actor_step=True, smoothing=False)
        q, q_target = terms["q"][0].detach(), terms["q_target"]
        td_error = (q - q_target).abs()
        if tensordict.device is not None:
            td_error = td_error.to(tensordict.device)
        tensordict.set(self.tensor_keys.priority, td_error, inplace=True)
        out = TensorDict(
            loss_actor=self.reduce(-terms["q_pi"][0], tensordict),
            loss_value=self.reduce(terms["critic_loss"], tensordict),
            td_error=td_error,
            pred_value=q,
            target_value=q_target,
            pred_value_max=q.max(),
            target_value_max=q_target.max(),
        )
        return out.update(stats(q_value=q.mean(), q_target=q_target.mean()))
