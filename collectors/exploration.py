"""Exploration policies run by the workers, and the policy-version tag every frame carries.

SAC explores by sampling its tanh-normal policy; TD3 and DDPG add Gaussian (or, for DDPG,
Ornstein-Uhlenbeck) noise to the deterministic action. Uniform random warm-up frames are the
collector's ``init_random_frames``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import Actor, AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule, SafeModule

from losses.sac import tanh_normal_net

VERSION_KEY = "policy_version"
_ACTOR_CLASSES = (Actor, SafeModule)


class PolicyVersion(torch.nn.Module):
    """Writes the version of the weights that acted into every frame.

    The version is a buffer, so it travels with each weight push: a frame's tag is the version
    of the weights that produced it, whatever the push timing.
    """

    def __init__(self):
        super().__init__()
        self.register_buffer("version", torch.zeros((), dtype=torch.int64))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.version.expand(observation.shape[:-1]).clone()


class ExplorationPolicy(TensorDictModuleBase):
    """observation → action, policy_version, as one module over plain tensors.

    SAC samples a = m + h tanh(μ + σ ε); TD3 and DDPG take clip(μ(s) + σ_rel h ε, low, high).
    Under a deterministic exploration type, both act with their mode. This is what TorchRL's
    composite below computes. The composite spent 2.2 s of a 6.5 s worker rollout profile
    (32 HalfCheetah envs) in TensorDict plumbing around 0.1 s of matmuls. ``module[0]`` is the
    actor, as in the composite, so weights load into it the same way.
    """

    def __init__(self, actor: TensorDictModule, net: nn.Module, action_spec: Bounded, stochastic: bool, noise: float):
        super().__init__()
        self.module = nn.ModuleList([actor, PolicyVersion()])
        # Inside the actor already: kept unregistered, so that its weights are pushed once.
        object.__setattr__(self, "net", net)
        self.stochastic, self.noise = stochastic, noise
        low, high = action_spec.space.low, action_spec.space.high
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())
        self.register_buffer("half_range", (high - low) / 2)
        self.in_keys, self.out_keys = ["observation"], ["action", VERSION_KEY]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get("observation")
        explore = exploration_type() in (ExplorationType.RANDOM, None)
        if self.stochastic:
            loc, scale = self.net(observation)
            u = loc + scale * torch.randn_like(loc) if explore else loc
            action = (self.high + self.low) / 2 + self.half_range * torch.tanh(u)
        else:
            action = self.net(observation)
            if explore:
                noisy = action + self.noise * self.half_range * torch.randn_like(action)
                action = torch.maximum(torch.minimum(noisy, self.high), self.low)
        td.set("action", action)
        td.set(VERSION_KEY, self.module[1](observation))
        return td


def _plain_net(actor: TensorDictModule, stochastic: bool) -> nn.Module | None:
    """The nn.Module inside the builders' actors: observation → (loc, scale) for SAC, → μ(s)
    for TD3/DDPG; None for an actor of another shape."""
    net = tanh_normal_net(actor) if stochastic else actor
    if type(net) not in (TensorDictModule, *_ACTOR_CLASSES) or list(net.in_keys) != ["observation"]:
        return None
    return net.module if list(net.out_keys) == (["loc", "scale"] if stochastic else ["action"]) else None


def exploration_policy(
    actor: TensorDictModule,
    action_spec: Bounded,
    stochastic: bool,
    noise: float = 0.1,
    ou_noise: bool = False,
) -> TensorDictModuleBase:
    """actor (+ action noise for deterministic actors) + version tag.

    Gaussian σ is relative to the action half-range, and the noisy action is clipped back into
    the bounds. The builders' actors run as one ``ExplorationPolicy``. Any other actor, and OU
    noise (state per env, reset at episode starts), run as TorchRL's composite.
    """
    net = None if ou_noise else _plain_net(actor, stochastic)
    if net is not None:
        return ExplorationPolicy(actor, net, action_spec, stochastic, noise)
    modules = [actor]
    if not stochastic:
        half_range = (action_spec.space.high - action_spec.space.low) / 2
        std = float(half_range[0]) if bool((half_range == half_range[0]).all()) else half_range
        if ou_noise:
            modules.append(OrnsteinUhlenbeckProcessModule(spec=action_spec, sigma=noise, annealing_num_steps=1))
        else:
            modules.append(
                AdditiveGaussianModule(
                    spec=action_spec, sigma_init=1.0, sigma_end=1.0, std=noise * std, safe=True
                )
            )
    modules.append(TensorDictModule(PolicyVersion(), in_keys=["observation"], out_keys=[VERSION_KEY]))
    # Only the action and its tag reach the buffer: loc, scale and noise state stay in the worker.
    return TensorDictSequential(*modules, selected_out_keys=["action", VERSION_KEY])
