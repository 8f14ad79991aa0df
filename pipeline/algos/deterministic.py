"""What DDPG and TD3 share: a deterministic actor μ(s) that explores with action noise."""

from __future__ import annotations

from dataclasses import dataclass

from collectors.errors import ConfigError
from pipeline.algos.base import AlgoConfig, Algorithm
from pipeline.fields import doc


@dataclass
class NoiseConfig(AlgoConfig):
    exploration_noise: float = doc("Gaussian exploration σ, in half-ranges", 0.1)
    ou_noise: bool = doc("Ornstein-Uhlenbeck exploration noise instead of Gaussian", False)

    def validate(self) -> None:
        super().validate()
        if not 0 <= self.exploration_noise < float("inf"):
            raise ConfigError(f"algo.exploration_noise: must be >= 0 and finite, got {self.exploration_noise}")


class Deterministic(Algorithm):
    stochastic = False
    policy = "deterministic: mu(s)"

    def actor(self, a: NoiseConfig, info):
        from losses import make_deterministic_actor

        return make_deterministic_actor(info.obs_dim, info.action_spec, a.width, a.depth)

    def exploration(self, actor, action_spec, a: NoiseConfig):
        from collectors.exploration import exploration_policy

        return exploration_policy(actor, action_spec, False, a.exploration_noise, a.ou_noise)
