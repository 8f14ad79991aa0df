"""SAC (Haarnoja et al. 2018, 2019): a tanh-normal policy that explores by sampling itself,
twin critics, and a temperature α learned towards a target entropy (v2) or fixed beside a
state value V(s) (v1)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional

from collectors.errors import ConfigError
from pipeline.algos.base import AlgoConfig, Algorithm, register
from pipeline.fields import doc


@dataclass
class SACConfig(AlgoConfig):
    num_qvalue_nets: int = doc("critics in the ensemble (twin Q = 2)", 2)
    alpha_init: float = doc("initial temperature α", 1.0)
    fixed_alpha: bool = doc("keep α fixed instead of learning it", False)
    target_entropy: Optional[float] = doc("target entropy H₀; null means −dim(A)", None)
    log_sigma_bounds: Optional[List[float]] = doc(
        "[low, high] that clamp the policy's log σ (the SAC paper's code: [-20, 2]); "
        "null maps it by TorchRL's biased softplus, σ > 0.01 with no upper bound", None)

    POSITIVE = AlgoConfig.POSITIVE + ("num_qvalue_nets", "alpha_init")

    def validate(self) -> None:
        super().validate()
        bounds = self.log_sigma_bounds
        if bounds is not None and not (
            len(bounds) == 2 and all(math.isfinite(b) for b in bounds) and bounds[0] < bounds[1]
        ):
            raise ConfigError(f"algo.log_sigma_bounds: must be [low, high], finite, low < high; got {list(bounds)}")


class SAC(Algorithm):
    name = "sac"
    config = SACConfig
    loss = "losses:SACLoss"
    torchrl_loss = "torchrl.objectives:SACLoss"
    stochastic = True
    policy = "deterministic: tanh of the mean"

    def actor(self, a: SACConfig, info):
        from losses import make_tanh_normal_actor

        return make_tanh_normal_actor(info.obs_dim, info.action_spec, a.width, a.depth, a.log_sigma_bounds)

    def loss_kwargs(self, a: SACConfig) -> dict:
        return {
            **super().loss_kwargs(a),
            "num_qvalue_nets": a.num_qvalue_nets,
            "alpha_init": a.alpha_init,
            "fixed_alpha": a.fixed_alpha,
            "target_entropy": "auto" if a.target_entropy is None else a.target_entropy,
        }


class SACv1(SAC):
    """SAC v1 (Haarnoja et al. 2018): every critic on the whole batch, V the only target network."""

    name = "sac_v1"
    benchmarked = False
    # α = 0.2 is the paper's reward scale 5 on most MuJoCo tasks (α = 1 / reward scale)
    defaults = {"alpha_init": 0.2, "fixed_alpha": True}
    paper_settings = {"paper_v1": True, "delay_qvalue": False, "delay_actor": False}

    def networks(self, a: SACConfig, info):
        from losses import make_value

        actor, qvalue, _ = super().networks(a, info)
        return actor, qvalue, make_value(info.obs_dim, a.width, a.depth)


register(SAC())
register(SACv1())
