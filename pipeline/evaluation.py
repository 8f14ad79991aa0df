"""Deterministic evaluation on separate env instances: tanh of the mean, or μ(s)."""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


def evaluate(policy: TensorDictModuleBase, env: EnvBase, max_steps: int) -> tuple[float, float]:
    """Mean and std of the undiscounted return of the first episode of each of ``env``'s envs.

    The episodes run side by side in one vector env (``make_env(env_id, episodes)``): one policy
    call a step for all of them, where one episode after another paid TorchRL's step and the
    policy's call for each env step. An env whose episode ended is reset and stepped on (a
    gymnasium vector env steps all its envs) until every env has ended one episode, or
    ``max_steps``; only the first episode counts. TorchRL's ``rollout`` either stops at the first
    env's end or runs all ``max_steps``, hence the loop.
    """
    envs = env.batch_size.numel()  # 1 for a single env's empty batch size
    returns = torch.zeros(envs)
    running = torch.ones(envs, dtype=torch.bool)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(max_steps):
            td, td_next = env.step_and_maybe_reset(policy(td))
            returns += td.get(("next", "reward")).reshape(envs) * running
            running &= ~td.get(("next", "done")).reshape(envs)
            if not running.any():
                break
            td = td_next
    mean = float(returns.mean())
    std = math.sqrt(float(((returns - mean) ** 2).mean()))
    return mean, std
