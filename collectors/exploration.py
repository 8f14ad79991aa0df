"""Exploration policies run by the workers, and the policy-version tag every frame carries.

SAC explores by sampling its tanh-normal policy; TD3 and DDPG add Gaussian (or, for DDPG,
Ornstein-Uhlenbeck) noise to the deterministic action. Uniform random warm-up frames are the
collector's ``init_random_frames``.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule

VERSION_KEY = "policy_version"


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


def exploration_policy(
    actor: TensorDictModule,
    action_spec: Bounded,
    stochastic: bool,
    noise: float = 0.1,
    ou_noise: bool = False,
) -> TensorDictSequential:
    """actor (+ action noise for deterministic actors) + version tag.

    Gaussian σ is relative to the action half-range; ``AdditiveGaussianModule`` projects the
    noisy action back into the bounds.
    """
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
