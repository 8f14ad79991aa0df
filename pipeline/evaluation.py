"""Deterministic evaluation on separate env instances: tanh of the mean, or μ(s)."""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


def evaluate(actor: TensorDictModuleBase, env: EnvBase, episodes: int, max_steps: int) -> tuple[float, float]:
    """Mean and std of the undiscounted return over ``episodes`` full episodes."""
    returns = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, actor, break_when_any_done=True)
            returns.append(float(rollout.get(("next", "reward")).sum()))
    mean = sum(returns) / len(returns)
    std = math.sqrt(sum((r - mean) ** 2 for r in returns) / len(returns))
    return mean, std
