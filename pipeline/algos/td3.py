"""TD3 (Fujimoto et al. 2018): DDPG with clipped double Q, delayed actor and target updates,
and target policy smoothing."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.algos.base import register
from pipeline.algos.deterministic import Deterministic, NoiseConfig
from pipeline.fields import doc


@dataclass
class TD3Config(NoiseConfig):
    num_qvalue_nets: int = doc("critics in the ensemble (twin Q = 2)", 2)
    policy_delay: int = doc("critic updates per actor update", 2)
    policy_noise: float = doc("target policy smoothing noise σ, in half-ranges", 0.2)
    noise_clip: float = doc("clip of the smoothing noise", 0.5)

    POSITIVE = NoiseConfig.POSITIVE + ("num_qvalue_nets", "policy_delay")


class TD3(Deterministic):
    name = "td3"
    config = TD3Config
    loss = "losses:TD3Loss"
    torchrl_loss = "torchrl.objectives:TD3Loss"
    # Fujimoto et al. 2018's code: the smoothing noise in action half-ranges
    paper_settings = {"relative_noise": True}

    def loss_kwargs(self, a: TD3Config) -> dict:
        return {
            **super().loss_kwargs(a),
            "num_qvalue_nets": a.num_qvalue_nets,
            "policy_delay": a.policy_delay,
            "policy_noise": a.policy_noise,
            "noise_clip": a.noise_clip,
        }


register(TD3())
