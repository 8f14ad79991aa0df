"""What the actor-critic losses share: batch checks, the batched critic ensemble, the TD target."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torch.func import functional_call
from torchrl.data import Bounded
from torchrl.modules import MLP
from torchrl.objectives import LossModule

from losses.networks import StateAction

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


#: Parameter-free layers that are not elementwise: a leading critic dim would change what they do.
_NOT_ELEMENTWISE = (nn.Softmax, nn.LogSoftmax, nn.Softmin, nn.Softmax2d, nn.GLU, nn.Flatten, nn.Unflatten)


class LinearChain:
    """An MLP (Linear layers between parameter-free ones) evaluated with plain matmuls.

    E stacked critics go through one broadcast matmul per layer, without ``torch.vmap`` and
    ``functional_call``: their dispatch was more than half of a SAC update's time at B=256 on
    2 cores. ``of`` returns None for any other network, and the losses then take the general
    path. The Linear weights are read from a params TensorDict, under the module's key prefix,
    once per params object: its leaves are updated in place (optimizer, target updates,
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
        elif num_inputs > 1 and type(module) is not MLP:
            return None
        layers = _flatten(module, prefix)
        if layers is None or not any(isinstance(layer, tuple) for layer in layers):
            return None
        return cls(layers)

    def __call__(
        self, params: TensorDictBase, *inputs: Tensor, detach: bool = False, index: int | slice | None = None
    ) -> Tensor:
        """The network's output; weights stacked as [E, out, in] give [E, B, out] from [B, in].
        ``index`` picks critics of the stack (an int: one, unstacked).

        A stack runs in the transposed layout, hᵀ = W hᵀ + b over [E, features, B]: the weight's
        gradient, gᵀ h, then comes out as [E, out, in], where h Wᵀ's would be its transpose and
        cost a copy of every weight per backward (12% of a critic's forward and backward here).
        """
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1)
        stacked = False  # x is [E, features, B]
        fresh = False  # x was allocated by the previous matmul, so a ReLU may overwrite it
        for layer in self.weights(params):
            if not isinstance(layer, tuple):
                relu = type(layer) is nn.ReLU
                if relu and detach and torch.compiler.is_compiling():
                    x = compiled_relu(x)
                else:
                    x = torch.relu_(x) if relu and fresh else layer(x)
                fresh = False
                continue
            fresh = True
            weight, bias = layer
            if index is not None:
                weight, bias = weight[index], None if bias is None else bias[index]
            if detach:
                weight, bias = weight.detach(), None if bias is None else bias.detach()
            if weight.dim() == 2:
                x = F.linear(x, weight, bias)
                continue
            if not stacked:  # [B, in] or [E, B, in] → [E, in, B]
                x, stacked = x.mT.expand(weight.shape[0], *x.shape[-1:], x.shape[-2]), True
            x = weight @ x if bias is None else torch.baddbmm(bias.unsqueeze(-1), weight, x)
        return x.mT if stacked else x


@torch.library.custom_op("offpolicy::relu", mutates_args=())
def compiled_relu(x: Tensor) -> Tensor:
    """ReLU as an op that Inductor calls rather than generates, with an opaque backward, for
    the chains with frozen weights (``detach``: the critics in the actor term).

    Inductor (torch 2.14, CPU) saves the mask (h ≤ 0) of a ReLU whose output no weight
    gradient needs as a bool tensor, and its generated float → bool store ran at 12 ns an
    element here: 3.6 ms of an 11 ms compiled SAC update, against 0.1 ms in eager. Opaque, the
    output itself is saved and the mask never stored. Where the weights train, the output is
    saved anyway and Inductor's own ReLU is cheaper than a Python op's dispatch: SAC at B=256,
    one thread, 15.0 → 13.0 ms of CPU an update with this op for the frozen chains only.
    """
    return torch.relu(x)


@compiled_relu.register_fake
def _(x: Tensor) -> Tensor:
    return torch.empty_like(x)


@torch.library.custom_op("offpolicy::relu_backward", mutates_args=())
def _relu_backward(grad: Tensor, out: Tensor) -> Tensor:
    return torch.ops.aten.threshold_backward(grad, out, 0)


@_relu_backward.register_fake
def _(grad: Tensor, out: Tensor) -> Tensor:
    return torch.empty_like(grad)


def _save_output(ctx, inputs, output) -> None:
    ctx.save_for_backward(output)


compiled_relu.register_autograd(lambda ctx, grad: _relu_backward(grad, ctx.saved_tensors[0]), setup_context=_save_output)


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
        self._q_chain = LinearChain.of(qvalue_network.module, ("module",), len(self._q_in_keys))
        in_dims = (0,) + (None,) * len(self._q_in_keys)
        self._q_ensemble = torch.vmap(self._q_call, in_dims, randomness="different")
        self._checked = False

    def _apply(self, fn, *args, **kwargs):
        """``.to()``/``.cuda()`` replace the parameter tensors: forget the chains' cached ones."""
        for chain in (getattr(self, "_q_chain", None), getattr(self, "_head", None)):
            if isinstance(chain, LinearChain):
                chain.clear()
        return super()._apply(fn, *args, **kwargs)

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
        args = tuple(action if k == "action" else src.get(k) for k in self._q_in_keys)
        critics = self.num_qvalue_nets if critics is None else critics
        if self._q_chain is not None and action.dim() == 2:
            if critics == 1:
                return self._q_chain(params, *args, detach=detach, index=0).squeeze(-1).unsqueeze(0)
            index = slice(None, critics) if critics < self.num_qvalue_nets else None
            return self._q_chain(params, *args, detach=detach, index=index).squeeze(-1)
        stacked = [params.get(k) for k in self._q_param_keys]
        if detach:
            stacked = [p.detach() for p in stacked]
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
