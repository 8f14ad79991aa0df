"""What the actor-critic losses share: batch checks, the batched critic ensemble, the TD target."""

from __future__ import annotations

import torch
from torch.func import functional_call
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.data import Bounded
from torchrl.objectives import LossModule

#: The transition keys every loss of the family reads (DESIGN.md's plug-in contract).
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
)


class BatchError(ValueError):
    """A batch that the loss cannot read: a missing key or a size that does not fit the networks."""


def find_action_spec(actor_network: TensorDictModule, action_spec: Bounded | None) -> Bounded:
    """The action bounds: given explicitly, or carried by the actor (TorchRL actors hold a spec)."""
    spec = action_spec if action_spec is not None else getattr(actor_network, "spec", None)
    if spec is not None and "action" in getattr(spec, "keys", lambda: ())():
        spec = spec["action"]
    if not isinstance(spec, Bounded):
        raise TypeError(
            "the loss needs the action bounds: pass action_spec=Bounded(...) or an actor with a "
            f"Bounded spec (got {type(spec).__name__})"
        )
    return spec


class ActorCriticLoss(LossModule):
    """Base of DDPG, TD3 and SAC: twin critics under ``qvalue_network_params`` (stacked on dim 0).

    Subclasses call ``_init_critics`` then implement ``forward(batch) -> TensorDict`` of ``loss_*``
    terms. The batch is read, never written.
    """

    gamma: float
    actor_network: TensorDictModule
    actor_network_params: TensorDictBase
    target_actor_network_params: TensorDictBase
    qvalue_network: TensorDictModule
    qvalue_network_params: TensorDictBase
    target_qvalue_network_params: TensorDictBase
    value_network: TensorDictModule
    value_network_params: TensorDictBase
    target_value_network_params: TensorDictBase

    def _init_bounds(self, actor_network: TensorDictModule, action_spec: Bounded | None) -> None:
        """The action bounds, as buffers so that they follow the loss to its device."""
        self.action_spec = find_action_spec(actor_network, action_spec)
        self.register_buffer("action_low", self.action_spec.space.low.clone())
        self.register_buffer("action_high", self.action_spec.space.high.clone())

    def _init_critics(
        self, qvalue_network: TensorDictModule, num_qvalue_nets: int, target: bool = True
    ) -> None:
        if num_qvalue_nets < 1:
            raise ValueError(f"num_qvalue_nets must be >= 1, got {num_qvalue_nets}")
        self.num_qvalue_nets = num_qvalue_nets
        self.convert_to_functional(
            qvalue_network, "qvalue_network", num_qvalue_nets, create_target_params=target
        )
        if not hasattr(qvalue_network, "module") or not isinstance(qvalue_network.module, torch.nn.Module):
            raise TypeError(
                "qvalue_network must be a TensorDictModule (e.g. torchrl ValueOperator) wrapping one "
                f"nn.Module, got {type(qvalue_network).__name__}"
            )
        self._q_in_keys = list(qvalue_network.in_keys)
        self._q_param_keys = list(self.qvalue_network_params.keys(True, True))
        self._q_param_names = [".".join(k[1:]) for k in self._q_param_keys]
        in_dims = (0,) + (None,) * len(self._q_in_keys)
        self._q_ensemble = torch.vmap(self._q_call, in_dims, randomness="different")
        self._checked = False

    def q_values(
        self,
        params: TensorDictBase,
        src: TensorDictBase,
        action: Tensor,
        detach: bool = False,
        critics: int | None = None,
    ) -> Tensor:
        """Q_i(s, a) for the first ``critics`` (default: all E) critics of ``params``: shape [E, B].

        The critics share one module and differ by their slice of the stacked ``params``; one
        ``torch.vmap`` over ``functional_call`` evaluates them all in a single batched call.
        ``detach`` evaluates Q with frozen weights, so the actor's gradient stops at the action.
        """
        stacked = [params.get(k) for k in self._q_param_keys]
        if detach:
            stacked = [p.detach() for p in stacked]
        args = tuple(action if k == "action" else src.get(k) for k in self._q_in_keys)
        critics = self.num_qvalue_nets if critics is None else critics
        if critics == 1:  # no ensemble to batch: skip vmap's overhead (DDPG, TD3's actor)
            return self._q_call([p[0] for p in stacked], *args).unsqueeze(0)
        return self._q_ensemble([p[:critics] for p in stacked], *args)

    def _q_call(self, params: list[Tensor], *args: Tensor) -> Tensor:
        named = dict(zip(self._q_param_names, params))
        return functional_call(self.qvalue_network.module, named, args, tie_weights=False).squeeze(-1)

    def td_target(self, batch: TensorDictBase, next_value: Tensor) -> Tensor:
        """y = r + γ (1 − terminated) V(s'): truncation bootstraps, termination does not."""
        reward = batch.get(("next", "reward")).squeeze(-1)
        terminated = batch.get(("next", "terminated")).squeeze(-1)
        return reward + self.gamma * (~terminated).to(reward.dtype) * next_value

    def check_batch(self, batch: TensorDictBase, action_dim: int) -> None:
        """Name the culprit of a bad batch once, instead of a shape error deep inside a matmul."""
        if self._checked:
            return
        keys = set(batch.keys(include_nested=True))
        for key in TRANSITION_KEYS:
            if key not in keys:
                raise BatchError(f"{type(self).__name__}: the batch has no key {key!r}")
        if batch.get("action").shape[-1] != action_dim:
            raise BatchError(
                f"{type(self).__name__}: key 'action' has size {batch.get('action').shape[-1]} "
                f"in its last dim, the actor's action space has {action_dim}"
            )
        obs = batch.get("observation")
        if obs.shape != batch.get(("next", "observation")).shape:
            raise BatchError(
                f"{type(self).__name__}: key ('next', 'observation') has shape "
                f"{tuple(batch.get(('next', 'observation')).shape)}, 'observation' has {tuple(obs.shape)}"
            )
        try:
            with torch.no_grad():
                self.policy_action(batch[:1].copy())
        except RuntimeError as err:
            raise BatchError(
                f"{type(self).__name__}: key 'observation' of shape {tuple(obs.shape)} does not fit "
                f"the actor network ({str(err).splitlines()[0]})"
            ) from None
        self._checked = True

    def policy_action(self, td: TensorDictBase) -> Tensor:
        """The action the actor takes (deterministic actors) or samples (stochastic ones)."""
        raise NotImplementedError


def stats(**values: Tensor) -> TensorDict:
    """Scalar diagnostics, detached so that no optimizer ever sees them."""
    return TensorDict({k: v.detach() for k, v in values.items()}, batch_size=[])
