"""What our actor-critic losses share: the matmul path for MLP networks and its TD0 target.

Our SACLoss, TD3Loss and DDPGLoss are TorchRL's classes, with TorchRL's constructor, keys, value
estimators, reductions and state_dict names. When the networks are MLPs and the settings are ones
the matmul path computes exactly (``FastPath.takes_fast_path``), ``forward`` runs on plain matmuls;
otherwise it is TorchRL's own ``forward``. Both give the same terms, draw for draw.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import unravel_key
from torch import Tensor, nn
from torchrl.modules import MLP
from torchrl.objectives import ValueEstimators
from torchrl.objectives.value import TD0Estimator
from torchrl.objectives.value.functional import td0_return_estimate

from losses.networks import StateAction


class BatchError(ValueError):
    """A batch that the loss cannot read: a missing key or a size that does not fit the networks."""


#: Parameter-free layers that are not elementwise: a leading critic dim would change what they do.
_NOT_ELEMENTWISE = (nn.Softmax, nn.LogSoftmax, nn.Softmin, nn.Softmax2d, nn.GLU, nn.Flatten, nn.Unflatten)


class LinearChain:
    """An MLP (Linear layers between parameter-free ones) evaluated with plain matmuls.

    E stacked critics go through one broadcast matmul per layer, without the dispatch of
    ``torch.vmap`` and ``functional_call`` (``docs/design.md``, *The matmul path*). ``of`` returns
    None for any other network, and the losses then take the general path. The Linear weights
    are read from a params TensorDict, under the module's key prefix, once per params object: its leaves are updated in place (optimizer, target updates,
    ``load_state_dict``); the owning loss calls ``clear`` when ``.to()`` replaces them.
    """

    def __init__(self, layers: list[tuple[str, ...] | nn.Module]):
        self.layers = layers
        self._weights: dict[int, tuple[TensorDictBase, list]] = {}

    def clear(self) -> None:
        self._weights.clear()

    def weights(self, params: TensorDictBase) -> list[tuple[Tensor, Tensor | None] | nn.Module]:
        """Each layer's (weight, bias), or the parameter-free module, read from ``params``."""
        cached = self._weights.get(id(params))
        if cached is not None and cached[0] is params:
            return cached[1]
        layers = [
            (params.get(layer + ("weight",)), params.get(layer + ("bias",), None)) if isinstance(layer, tuple) else layer
            for layer in self.layers
        ]
        if not torch.compiler.is_compiling():
            self._weights[id(params)] = (params, layers)
        return layers

    @classmethod
    def of(cls, module: nn.Module, prefix: tuple[str, ...], num_inputs: int) -> LinearChain | None:
        """The chain of ``module`` when it is a torchrl ``MLP``, an ``nn.Sequential`` of
        MLPs and parameter-free layers, or our ``StateAction`` around one; else None.
        Several inputs are concatenated, as ``MLP`` and ``StateAction`` do (a bare Sequential
        takes one)."""
        if type(module) is StateAction:
            module, prefix = module.net, prefix + ("net",)
        if type(module) not in (MLP, nn.Sequential) or (num_inputs > 1 and type(module) is not MLP):
            return None
        layers = _flatten(module, prefix)
        if layers is None or not any(isinstance(layer, tuple) for layer in layers):
            return None
        return cls(layers)

    def __call__(self, params: TensorDictBase, *inputs: Tensor, detach: bool = False) -> Tensor:
        """The network's output; weights stacked as [E, out, in] give [E, B, out] from [B, in].

        A stack runs in the transposed layout, hᵀ = W hᵀ + b over [E, features, B]: the weight's
        gradient, gᵀ h, then comes out as [E, out, in], where h Wᵀ's would be its transpose and
        cost a copy of every weight per backward.
        """
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1)
        stacked = False  # x is [E, features, B]
        fresh = False  # x was allocated by the previous matmul, so a ReLU may overwrite it
        for layer in self.weights(params):
            if not isinstance(layer, tuple):
                x = torch.relu_(x) if type(layer) is nn.ReLU and fresh else layer(x)
                fresh = False
                continue
            fresh = True
            weight, bias = layer
            if detach:
                weight, bias = weight.detach(), None if bias is None else bias.detach()
            if weight.dim() == 2:
                x = F.linear(x, weight, bias)
                continue
            if not stacked:  # [B, in] or [E, B, in] → [E, in, B]
                x, stacked = x.mT.expand(weight.shape[0], *x.shape[-1:], x.shape[-2]), True
            x = weight @ x if bias is None else torch.baddbmm(bias.unsqueeze(-1), weight, x)
        return x.mT if stacked else x


def _flatten(module: nn.Module, prefix: tuple[str, ...]) -> list[tuple[str, ...] | nn.Module] | None:
    """The leaves of nested MLPs/Sequentials: Linear keys, or the parameter-free layers."""
    if type(module) is MLP and module._reshape_out:
        return None
    layers: list[tuple[str, ...] | nn.Module] = []
    for name, child in module.named_children():
        key = prefix + (name,)
        if type(child) in (MLP, nn.Sequential):
            inner = _flatten(child, key)
            if inner is None:
                return None
            layers += inner
        elif type(child) is nn.Linear:
            layers.append(key)
        elif isinstance(child, _NOT_ELEMENTWISE) or any(True for _ in child.parameters()) or any(
            True for _ in child.buffers()
        ):
            return None
        else:
            layers.append(child)
    return layers


def torchrl_out_keys(cls: type) -> list:
    """A TorchRL loss's class-level ``out_keys``. tensordict turns that list into a property at
    the class's first instance; a subclass instantiated first must hold its own list."""
    keys = cls.__dict__.get("out_keys")
    return list(keys) if isinstance(keys, list) else list(cls._out_keys)


class FastPath:
    """The matmul path of a TorchRL actor-critic loss whose critic is an MLP.

    Mixed into a subclass of TorchRL's loss, after its ``__init__``: ``init_fast_path(critic, ...)``
    names the critic (``"qvalue_network"``, stacked critics; ``"value_network"``, DDPG's one).
    ``takes_fast_path(batch)`` says, per call, whether ``forward`` may take this path; everything
    else is TorchRL's code. The path reads the loss's ``tensor_keys`` and its TD0 estimator's
    keys and γ, reduces with TorchRL's ``_reduce_loss`` (``priority_weight``, loss masks, "mean"
    or "sum") and writes ``td_error`` into the batch as TorchRL's does.
    """

    _critic: str
    _critic_chain: LinearChain | None

    def init_fast_path(self, critic: str, separate_losses: bool, gamma: float | None) -> None:
        if gamma is not None:  # the TD0 discount given to the constructor, which TorchRL's refuse
            self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        module = getattr(self, critic)
        self._critic = critic
        self._critic_chain = None
        # Shared actor/critic weights (separate_losses) are detached by TorchRL per term: general path.
        if not separate_losses and isinstance(getattr(module, "module", None), nn.Module):
            self._critic_chain = LinearChain.of(module.module, ("module",), len(module.in_keys))
        self._checked = False

    def _apply(self, fn, *args, **kwargs):
        """``.to()``/``.cuda()`` replace the parameter tensors: forget the chains' cached ones."""
        for chain in (getattr(self, "_critic_chain", None), getattr(self, "_head", None)):
            if isinstance(chain, LinearChain):
                chain.clear()
        return super()._apply(fn, *args, **kwargs)

    def takes_fast_path(self, batch: TensorDictBase) -> bool:
        """MLP critics, a flat batch, a reduced loss and TorchRL's TD0 target (TD(λ) and TD(1)
        need trajectories; TorchRL computes them)."""
        estimator = self.value_estimator
        return (
            self._critic_chain is not None
            and batch.batch_dims == 1
            and self.reduction != "none"
            and type(estimator) is TD0Estimator
            and not estimator.average_rewards
            and self.action_key in getattr(self, self._critic).in_keys
        )

    @property
    def action_key(self):
        """The key of the action the critic reads."""
        return self.tensor_keys.action

    def critic_params(self, target: bool = False) -> TensorDictBase:
        """The critics' weights, or their target copy; without one (``delay_*=False``), TorchRL
        bootstraps from the online weights, read here without their gradient."""
        name = f"{self._critic}_params"
        return self._modules[f"target_{name}"] if target and f"target_{name}" in self._modules else getattr(self, name)

    def q_values(self, params: TensorDictBase, td: TensorDictBase, action: Tensor, detach: bool = False) -> Tensor:
        """Q_i(s, a) of every critic of ``params``, [E, B]; E = 1 for an unstacked critic (DDPG)."""
        args = [action if k == self.action_key else td.get(k) for k in getattr(self, self._critic).in_keys]
        q = self._critic_chain(params, *args, detach=detach).squeeze(-1)
        return q if q.dim() == 2 else q.unsqueeze(0)

    def td_target(self, batch: TensorDictBase, next_value: Tensor) -> Tensor:
        """y = r + γⁿ (1 − terminated) V(s'), TorchRL's TD0 target: terminated defaults to done,
        n to 1 (``steps_to_next_obs`` of an n-step batch); truncation bootstraps."""
        estimator = self.value_estimator
        keys = estimator.tensor_keys
        reward = batch.get(("next", keys.reward))
        terminated = batch.get(("next", keys.terminated), default=None)
        if terminated is None:
            terminated = batch.get(("next", keys.done))
        if estimator.gamma.device != reward.device:
            estimator.gamma = estimator.gamma.to(reward.device)
        gamma = estimator.gamma
        steps = batch.get(keys.steps_to_next_obs, default=None)
        if steps is not None:
            gamma = gamma ** steps.view_as(reward)
        return td0_return_estimate(gamma, next_value.unsqueeze(-1), reward, terminated).squeeze(-1)

    def reduce(self, loss: Tensor, batch: TensorDictBase) -> Tensor:
        """TorchRL's reduction: importance weights (``priority_weight``) and loss masks included."""
        return self._reduce_loss(loss, tensordict=batch, weights=self._maybe_get_priority_weight(batch))

    def check_batch(self, batch: TensorDictBase) -> None:
        """Name the culprit of a bad batch once, instead of a shape error deep inside a matmul.
        Only for MLP critics: TorchRL's own errors speak for other networks and batch layouts."""
        if self._checked or self._critic_chain is None:
            return
        name = type(self).__name__
        keys = set(batch.keys(True))
        actor_keys = list(self.actor_network.in_keys)
        critic_keys = list(getattr(self, self._critic).in_keys)
        estimator_keys = self.value_estimator.tensor_keys
        required = [
            *dict.fromkeys(actor_keys + critic_keys),
            *(("next", k) for k in dict.fromkeys(actor_keys + critic_keys) if k != self.action_key),
            ("next", estimator_keys.reward),
            ("next", estimator_keys.done),
        ]
        for key in required:
            if unravel_key(key) not in keys:
                raise BatchError(f"{name}: the batch has no key {unravel_key(key)!r}")
        for key in actor_keys:
            now, nxt = batch.get(key), batch.get(("next", key))
            if now.shape != nxt.shape:
                raise BatchError(
                    f"{name}: key {unravel_key(('next', key))!r} has shape {tuple(nxt.shape)}, "
                    f"{unravel_key(key)!r} has {tuple(now.shape)}"
                )
        given = batch.get(self.action_key)
        try:  # a trial action, on a forked generator: the first batch draws what TorchRL's would
            with torch.no_grad(), torch.random.fork_rng(devices=[given.device] if given.device.type == "cuda" else []):
                action = self.policy_action(batch[:1].copy())
        except RuntimeError as err:
            shapes = ", ".join(f"{unravel_key(k)!r} of shape {tuple(batch.get(k).shape)}" for k in actor_keys)
            raise BatchError(f"{name}: {shapes} does not fit the actor network ({str(err).splitlines()[0]})") from None
        if given.shape[-1] != action.shape[-1]:
            raise BatchError(
                f"{name}: key {self.action_key!r} has size {given.shape[-1]} in its last dim, "
                f"the actor's actions have {action.shape[-1]}"
            )
        self._checked = True

    def policy_action(self, td: TensorDictBase) -> Tensor:
        """The action the actor takes (deterministic actors) or samples (stochastic ones)."""
        raise NotImplementedError


def stats(**values: Tensor) -> TensorDict:
    """Scalar diagnostics, detached so that no optimizer ever sees them."""
    return TensorDict({k: v.detach() for k, v in values.items()}, batch_size=[])
