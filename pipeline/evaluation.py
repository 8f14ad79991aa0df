"""Deterministic evaluation on separate env instances: tanh of the mean, or μ(s)."""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

#: The evaluation envs' seed is the run's seed plus this: the workers' envs are seeded from the
#: run's seed on, and an evaluation's episodes are then drawn apart from every worker's.
EVAL_SEED = 10_000


@dataclass
class Evaluation:
    """The returns of one evaluation, one episode an env; the recorded episodes' frames, their
    rewards step by step, and the frames' rate in the env's own time."""

    returns: list[float]
    frames: list[list[np.ndarray]] = field(default_factory=list)
    rewards: list[list[float]] = field(default_factory=list)
    fps: float = 30.0

    @property
    def mean(self) -> float:
        return sum(self.returns) / len(self.returns)

    @property
    def std(self) -> float:
        return math.sqrt(sum((r - self.mean) ** 2 for r in self.returns) / len(self.returns))

    @property
    def stderr(self) -> float:
        """The standard error of the mean: how far another draw of as many episodes may land."""
        n = len(self.returns)
        return self.std * math.sqrt(n / (n - 1)) / math.sqrt(n) if n > 1 else float("nan")


@contextmanager
def one_thread():
    """The policy's few rows a step on one thread, wherever it runs: the learner's thread count
    (measured while it trains) and ``offpolicy eval``'s then compute the same actions to the
    bit, so an evaluation reproduces from its checkpoint."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def evaluate(policy: TensorDictModuleBase, env: EnvBase, max_steps: int, seed: int | None = None,
             record: int = 0, every: int = 1, max_frames: int | None = None) -> Evaluation:
    """The undiscounted return of the first episode of each of ``env``'s envs.

    The episodes run side by side in one vector env (``make_env(env_id, episodes)``): one policy
    call a step for all of them, where one episode after another paid TorchRL's step and the
    policy's call for each env step. An env whose episode ended is reset and stepped on (a
    gymnasium vector env steps all its envs) until every env has ended one episode, or
    ``max_steps``; only the first episode counts. TorchRL's ``rollout`` either stops at the first
    env's end or runs all ``max_steps``, hence the loop.

    ``seed`` seeds the envs first (env i with seed + i), so that the same seed, episode count and
    weights give the same returns. The ``record`` first envs are rendered every ``every`` steps
    of their episode, from its first state to the one its last action is taken in, up to
    ``max_frames`` frames (the env is built with ``render_mode="rgb_array"``).
    """
    if seed is not None:
        env.set_seed(seed)
    renderers = rendered_envs(env)[:record]
    envs = env.batch_size.numel()  # 1 for a single env's empty batch size
    returns = torch.zeros(envs)
    running = torch.ones(envs, dtype=torch.bool)
    frames: list[list[np.ndarray]] = [[] for _ in renderers]
    cap = max_frames or max_steps + 1
    rewards: list[list[float]] = [[] for _ in renderers]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), one_thread():
        td = env.reset()
        _render(renderers, running, frames, cap)
        for step in range(1, max_steps + 1):
            td, td_next = env.step_and_maybe_reset(policy(td))
            reward = td.get(("next", "reward")).reshape(envs)
            for i in range(len(renderers)):
                if running[i]:
                    rewards[i].append(float(reward[i]))
            returns += reward * running
            running &= ~td.get(("next", "done")).reshape(envs)
            if not running.any():
                break
            if step % every == 0 and step < max_steps:  # a frame for each state an action is taken in
                _render(renderers, running, frames, cap)
            td = td_next
    fps = float(renderers[0].metadata.get("render_fps") or 30) / every if renderers else 30.0
    return Evaluation([float(r) for r in returns], frames, rewards, fps)


def rendered_envs(env: EnvBase) -> list:
    """The gymnasium envs inside a TorchRL env of ``make_env``, in batch order."""
    inner = env._env
    return list(getattr(inner, "envs", [inner]))


def _render(renderers: list, running: torch.Tensor, frames: list[list[np.ndarray]], cap: int) -> None:
    """A frame of each recorded env whose first episode is still running, ``cap`` at most."""
    for i, gym_env in enumerate(renderers):
        if running[i] and len(frames[i]) < cap:
            frames[i].append(gym_env.render())
