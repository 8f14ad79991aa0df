"""n-step transitions, made in each worker from its own rollouts before they reach the buffer."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import MultiStepTransform

#: The keys of the end of a step: TorchRL leaves them at the window's first step.
END_KEYS = ("done", "terminated", "truncated")
#: What TorchRL's transform adds that no loss reads: not stored.
UNREAD_KEYS = ("gamma", "nonterminal", ("next", "original_reward"))


class NStepReturns(MultiStepTransform):
    """TorchRL's ``MultiStepTransform`` as a collector's ``postproc``, with the end of each window
    marked where the window ends.

    Each rollout, ``[envs, time]`` or ``[time]``, continues the previous one of the same envs:
    the last ``n_steps`` frames of each env wait for the next rollout, so a window that straddles
    two batches is whole and no frame is lost or repeated at a batch edge. The transition from
    step t carries the discounted sum of the rewards of steps t … t+k−1 (``("next", "reward")``),
    the observation after step t+k−1, and ``steps_to_next_obs`` = k, where the window stops at
    ``n_steps`` or at the end of the episode, whichever comes first.

    TorchRL's transform leaves ``("next", "terminated")`` (and done, truncated) at step t: a
    window that ends in a termination then bootstraps from the terminal state (shown in
    tests/test_nstep.py). Here they are those of step t+k−1, so a loss reads the end of the
    window: a termination stops the return, a truncation bootstraps with γᵏ.

    A fresh instance starts its windows afresh: a restarted worker's first rollout never joins
    the frames its predecessor held back. ``held``, a shared counter, counts the frames held
    back, which the learner counts as collected.
    """

    def __init__(self, n_steps: int, gamma: float, held=None):
        super().__init__(n_steps, gamma)
        self.held = held

    def forward(self, rollout: TensorDictBase) -> TensorDictBase:
        """The transitions of ``rollout`` (and of the frames held back before it) whose windows
        are complete."""
        held_before = 0 if self._buffer is None else self._buffer.batch_size.numel()
        if self._buffer is not None:
            self._buffer = _aligned(self._buffer, rollout)
        out = self._inv_call(rollout)
        if self.held is not None:
            with self.held.get_lock():
                self.held.value += self._buffer.batch_size.numel() - held_before
        if out is None:
            return rollout[..., :0]
        ends = torch.cat([out.get("next").select(*END_KEYS, strict=False),
                          self._buffer.get("next").select(*END_KEYS, strict=False)], -1)
        steps = out.get("steps_to_next_obs")
        last = torch.arange(steps.shape[-1]).expand_as(steps) + steps - 1
        out.get("next").update(ends.gather(-1, last))
        return out.exclude(*UNREAD_KEYS)


def _aligned(held: TensorDictBase, rollout: TensorDictBase) -> TensorDictBase:
    """The held frames with the rollout's keys, those they lack as zeros: the random frames
    before learning starts carry no policy version, the policy's do."""
    keys = set(rollout.keys(True, True))
    if keys == set(held.keys(True, True)):
        return held
    aligned = held.select(*keys, strict=False)
    for key in keys - set(aligned.keys(True, True)):
        value = rollout.get(key)
        aligned.set(key, torch.zeros(held.batch_size + value.shape[rollout.ndim:], dtype=value.dtype))
    return aligned


def episode_ends(frames: TensorDictBase) -> torch.Tensor:
    """A mask of the transitions that start at an episode's last step: one per episode, whether
    the transitions span one step or ``n``."""
    done = frames.get(("next", "done")).squeeze(-1)
    steps = frames.get("steps_to_next_obs", None)
    return done if steps is None else done & (steps.reshape(done.shape) == 1)
