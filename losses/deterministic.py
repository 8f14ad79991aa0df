"""Deterministic actor-critics: TD3 (Fujimoto et al. 2018) and DDPG (Lillicrap et al. 2015).

DDPG is TD3 with one critic, no target policy smoothing and an actor step every update: one code
path, configured.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.data import Bounded

from losses.common import ActorCriticLoss, stats


class TD3Loss(ActorCriticLoss):
    """TD3 as a TorchRL ``LossModule``.

    ``loss_qvalue``: Σ_i mean (Q_i(s,a) − y)², y = r + γ(1−d) min_i Q⁻_i(s', ã'),
    ã' = clip(μ⁻(s') + clip(ε, −c, c), low, high), ε ~ N(0, σ²) scaled to the action half-range.
    ``loss_actor`` = −Q_1(s, μ(s)) is present only on every ``policy_delay``-th call: its presence
    is the learner's signal to step the actor and the target networks (delayed policy updates).
    """

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        *,
        action_spec: Bounded | None = None,
        num_qvalue_nets: int = 2,
        policy_delay: int = 2,
        policy_noise: float = 0.2,
        noise_clip: float = 0.5,
        gamma: float = 0.99,
    ):
        super().__init__()
        if policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {policy_delay}")
        if policy_noise < 0 or noise_clip < 0:
            raise ValueError(f"policy_noise and noise_clip must be >= 0, got {policy_noise}, {noise_clip}")
        self.gamma = gamma
        self.policy_delay = policy_delay
        self.policy_noise = policy_noise
        self.noise_clip = noise_clip
        self._init_bounds(actor_network, action_spec)
        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        self._init_critics(qvalue_network, num_qvalue_nets)
        # Updates since the last actor update, mod policy_delay: an int that takes policy_delay
        # values, so that torch.compile builds one graph per phase (a growing count recompiled
        # at every call until dynamo's limit, then ran eager).
        self._phase = 0

    def get_extra_state(self) -> dict:
        return {"phase": self._phase}

    def set_extra_state(self, state: dict) -> None:
        # checkpoints written before the phase kept the count of calls
        self._phase = state["phase"] if "phase" in state else state["calls"] % self.policy_delay

    def policy_action(self, td: TensorDictBase, params: TensorDictBase | None = None) -> Tensor:
        params = self.actor_network_params if params is None else params
        with params.to_module(self.actor_network):
            return self.actor_network(td.select(*self.actor_network.in_keys)).get("action")

    def forward(self, batch: TensorDictBase) -> TensorDict:
        self.check_batch(batch, self.action_spec.shape[-1])
        self._phase = (self._phase + 1) % self.policy_delay
        with torch.no_grad():
            next_action = self.policy_action(batch.get("next"), self.target_actor_network_params)
            if self.policy_noise > 0:
                half_range = (self.action_high - self.action_low) / 2
                noise = (torch.randn_like(next_action) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
                next_action = (next_action + noise * half_range).clamp(self.action_low, self.action_high)
            q_next = self.q_values(
                self.target_qvalue_network_params, batch.get("next"), next_action
            ).min(0).values
            q_target = self.td_target(batch, q_next)
        q = self.q_values(self.qvalue_network_params, batch, batch.get("action"))
        out = TensorDict(loss_qvalue=(q - q_target).pow(2).mean(-1).sum(0), batch_size=[])
        if self._phase == 0:
            action = self.policy_action(batch)
            q_pi = self.q_values(self.qvalue_network_params, batch, action, detach=True, critics=1)
            out["loss_actor"] = -q_pi[0].mean()
        return out.update(stats(q_value=q.mean(), q_target=q_target.mean()))


class DDPGLoss(TD3Loss):
    """DDPG: y = r + γ(1−d) Q⁻(s', μ⁻(s')), actor −Q(s, μ(s)) at every update."""

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        *,
        action_spec: Bounded | None = None,
        gamma: float = 0.99,
    ):
        super().__init__(
            actor_network,
            qvalue_network,
            action_spec=action_spec,
            num_qvalue_nets=1,
            policy_delay=1,
            policy_noise=0.0,
            gamma=gamma,
        )
