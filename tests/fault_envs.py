"""Gymnasium envs that fail on a schedule, for the reliability tests.

Use them as ``env=fault_envs:<Id>``: the workers import this module, which registers them. The
schedule comes from the environment (inherited by the workers): ``FAULT_STEP``, the step of
each env instance that fails; ``FAULT_ONCE``, a file whose creation lets only the first env
that reaches the step fail, in whichever worker.
"""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv


class FaultyPendulum(PendulumEnv):
    """Pendulum that raises, or returns a NaN reward or observation, at ``FAULT_STEP``."""

    def __init__(self, fault: str = "raise", **kwargs):
        super().__init__(**kwargs)
        self.fault = fault
        self.at_step = int(os.environ.get("FAULT_STEP", "300"))
        self.steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.steps += 1
        if self.steps % self.at_step == 0 and self._my_turn():
            if self.fault == "raise":
                raise RuntimeError(f"scheduled fault at step {self.steps}")
            if self.fault == "nan_reward":
                reward = float("nan")
            if self.fault == "nan_observation":
                obs = obs * float("nan")
        return obs, reward, terminated, truncated, info

    @staticmethod
    def _my_turn() -> bool:
        once = os.environ.get("FAULT_ONCE")
        if not once:
            return True
        try:
            os.close(os.open(once, os.O_CREAT | os.O_EXCL))
            return True
        except FileExistsError:
            return False


for fault, name in (("raise", "RaisingPendulum"), ("nan_reward", "NaNRewardPendulum"), ("nan_observation", "NaNObsPendulum")):
    gym.register(f"{name}-v0", entry_point=FaultyPendulum, max_episode_steps=200, kwargs={"fault": fault})


class StartupFaultPendulum(PendulumEnv):
    """Pendulum whose construction in a worker process SIGKILLs or SIGSTOPs that worker
    (``FAULT_INIT``: kill or stop), before its first batch; the learner's own copies (its probe
    and eval envs) build normally."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        import multiprocessing
        import signal

        fault = os.environ.get("FAULT_INIT")
        if fault and multiprocessing.parent_process() is not None and FaultyPendulum._my_turn():
            os.kill(os.getpid(), signal.SIGKILL if fault == "kill" else signal.SIGSTOP)


gym.register("StartupFaultPendulum-v0", entry_point=StartupFaultPendulum, max_episode_steps=200)


class StopHoldingPendulum(PendulumEnv):
    """Pendulum whose worker, at ``FAULT_STEP`` (once: ``FAULT_ONCE``, into which it writes the
    time and its pid), takes the lock ``held()`` gives and SIGSTOPs itself holding it."""

    steps = 0

    def held(self):
        raise NotImplementedError

    def step(self, action):
        import multiprocessing
        import signal
        from pathlib import Path

        out = super().step(action)
        self.steps += 1
        at_step = int(os.environ.get("FAULT_STEP", "300"))
        if self.steps == at_step and multiprocessing.parent_process() is not None and FaultyPendulum._my_turn():
            with self.held():
                Path(os.environ["FAULT_ONCE"]).write_text(f"{time.time()} {os.getpid()}")
                os.kill(os.getpid(), signal.SIGSTOP)
        return out


class GateStopPendulum(StopHoldingPendulum):
    """Stopped inside a claim: holding the run's insert-gate lock (``FAULT_GATE``: the gate's state file)."""

    def held(self):
        from pathlib import Path

        from collectors.rate_limiter import InsertGate

        gate = object.__new__(InsertGate)  # the worker's own gate, as unpickled in it
        gate.__dict__.update(path=Path(os.environ["FAULT_GATE"]), frames_per_batch=0, _state=None)
        return gate.locked()


gym.register("GateStopPendulum-v0", entry_point=GateStopPendulum, max_episode_steps=200)


class WriteStopPendulum(StopHoldingPendulum):
    """Stopped mid-write: holding the replay buffer's write lock, as its extend does."""

    def held(self):
        import gc

        from collectors.replay import OwnedLock

        (lock,) = [o for o in gc.get_objects() if isinstance(o, OwnedLock)]  # the worker's buffer's, unpickled
        return lock


gym.register("WriteStopPendulum-v0", entry_point=WriteStopPendulum, max_episode_steps=200)


class HangOnClosePendulum(PendulumEnv):
    """Pendulum whose ``close()`` in a worker process never returns: the worker cannot stop."""

    def close(self):
        import multiprocessing

        if multiprocessing.parent_process() is not None:
            time.sleep(3600)
        super().close()


gym.register("HangOnClosePendulum-v0", entry_point=HangOnClosePendulum, max_episode_steps=200)


class Counter(gym.Env):
    """Known rewards for the n-step tests: the observation is (step t, episode parity), the
    reward at step t is 1 + t. Even episodes terminate after ``TERMINATE_AFTER`` steps, odd
    ones run into the time limit (truncation after ``TIME_LIMIT`` steps). ``FAULT_STEP`` (with
    ``FAULT_ONCE``) makes one env raise at that step of its life, mid-episode."""

    TERMINATE_AFTER, TIME_LIMIT = 7, 10
    observation_space = gym.spaces.Box(-1e3, 1e3, (2,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)

    def __init__(self):
        self.episodes, self.t, self.lived = -1, 0, 0
        self.at_step = int(os.environ.get("FAULT_STEP", "0"))

    def _obs(self):
        return np.array([self.t, self.episodes % 2], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episodes, self.t = self.episodes + 1, 0
        return self._obs(), {}

    def step(self, action):
        reward = 1.0 + self.t
        self.t, self.lived = self.t + 1, self.lived + 1
        if self.at_step and self.lived == self.at_step and FaultyPendulum._my_turn():
            raise RuntimeError(f"scheduled fault at step {self.lived}")
        terminated = self.episodes % 2 == 0 and self.t == self.TERMINATE_AFTER
        return self._obs(), reward, terminated, False, {}


gym.register("Counter-v0", entry_point=Counter, max_episode_steps=Counter.TIME_LIMIT)
