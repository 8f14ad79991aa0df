"""What a worker checks around every ``env.step``, and how it reports a fault to the learner.

TorchRL 0.14.1 stores NaN rewards and wrong action shapes silently, and a worker that raises
only prints its traceback to stderr. ``EnvGuard`` wraps each gymnasium env in a worker: it
rejects a bad action before ``env.step``, stops on (or truncates at) a non-finite observation
or reward, and writes any fault as JSON into the run's fault folder, where the learner reads
which worker failed, how and where.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import signal
import traceback
from pathlib import Path

import gymnasium as gym
import numpy as np

NON_FINITE_MODES = ("stop", "drop")


class ActionError(ValueError):
    """A policy produced an action the env must not receive (wrong shape, NaN, out of bounds)."""


class NonFiniteError(ValueError):
    """An env produced a non-finite observation or reward."""


#: Faults that a restart would only repeat: the run stops instead.
FATAL = (ActionError.__name__, NonFiniteError.__name__)


class EnvGuard(gym.Wrapper):
    """Checks one env of one worker; ``non_finite='drop'`` ends the episode at a non-finite step
    (the replay buffer then drops that transition) instead of stopping the run."""

    def __init__(self, env: gym.Env, worker: int, index: int = 0, fault_dir: Path | None = None, non_finite: str = "stop"):
        super().__init__(env)
        self.worker, self.index, self.steps = worker, index, 0
        self.checks = True  # off under a VectorEnvGuard, which checks the whole batch
        self.fault_dir = fault_dir
        self.non_finite = non_finite
        space = env.action_space
        self._shape = space.shape
        # float32 policies round the bounds: a relative slack of 1e-5 is not an out-of-bounds action.
        slack = 1e-5 * np.maximum(1.0, np.abs(space.high - space.low))
        self.low, self.high = space.low - slack, space.high + slack
        self._bounded = bool(np.isfinite(self.low).all() and np.isfinite(self.high).all())

    @property
    def where(self) -> str:
        return f"worker {self.worker}, env {self.index}, step {self.steps}"

    def reset(self, **kwargs):
        obs, info = self._call(self.env.reset, **kwargs)
        if not np.isfinite(obs).all():
            self._fail(NonFiniteError(f"non-finite observation {obs} at reset from {self.where}"))
        return obs, info

    def step(self, action):
        """The env's step between checks. The checks cost one comparison per array when all is
        well (NaN fails a bound), and the info dict is dropped: TorchRL reads none of it, and
        merging it costs a vector env a share of its worker's time."""
        if self.checks:
            action = np.asarray(action)
            if action.shape != self._shape or not _in_bounds(action, self.low, self.high, self._bounded):
                self._reject(action)
        obs, reward, terminated, truncated, _ = self._call(self.env.step, action)
        self.steps += 1
        if self.checks and not (
            np.isfinite(obs).all() and (math.isfinite(reward) if isinstance(reward, float) else np.isfinite(reward).all())
        ):
            truncated = self._non_finite(obs, reward) or truncated
        return obs, reward, terminated, truncated, {}

    def _reject(self, action: np.ndarray) -> None:
        space = self.action_space
        if action.shape != self._shape:
            self._fail(ActionError(f"action of shape {action.shape} from {self.where}; the env takes {self._shape}"))
        if not np.isfinite(action).all():
            self._fail(ActionError(f"non-finite action {action} from {self.where}"))
        self._fail(ActionError(f"action {action} outside the bounds [{space.low}, {space.high}] from {self.where}"))

    def _non_finite(self, obs, reward) -> bool:
        """Stop the run, or (``drop``) truncate the episode here: the buffer drops this transition."""
        if self.non_finite == "stop":
            key, value = ("observation", obs) if not np.isfinite(obs).all() else ("reward", reward)
            self._fail(
                NonFiniteError(
                    f"non-finite {key} {value} from {self.where} "
                    f"(collector.non_finite=drop drops and counts such transitions instead)"
                )
            )
        return True

    def _call(self, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Exception as err:
            self._report(err, traceback.format_exc())
            raise

    def _fail(self, err: Exception):
        self._report(err, "".join(traceback.format_stack()[:-1]))
        raise err

    def _report(self, err: Exception, trace: str) -> None:
        if self.fault_dir is None:
            return
        fault = {"worker": self.worker, "type": type(err).__name__, "message": str(err), "traceback": trace}
        path = Path(self.fault_dir) / f"worker-{self.worker}-{os.getpid()}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(fault))
        os.replace(tmp, path)


def _in_bounds(action: np.ndarray, low: np.ndarray, high: np.ndarray, bounded: bool) -> bool:
    """low ≤ action ≤ high, and finite: NaN fails a bound, so only an unbounded space checks it."""
    return bool(((action >= low) & (action <= high)).all() and (bounded or np.isfinite(action).all()))


class VectorEnvGuard(gym.vector.VectorWrapper):
    """``EnvGuard``'s checks over a sync vector env of guarded envs, on the whole batch at once:
    one comparison per array a step instead of one per env. A failing row is handed to its env's guard, which names it and acts as alone.
    The per-env guards still step (counting steps, dropping the info dict, reporting raises)."""

    def __init__(self, env: gym.vector.SyncVectorEnv):
        super().__init__(env)
        self.guards: list[EnvGuard] = list(env.envs)
        for guard in self.guards:
            guard.checks = False
        self.low = np.stack([guard.low for guard in self.guards])
        self.high = np.stack([guard.high for guard in self.guards])
        self._bounded = all(guard._bounded for guard in self.guards)
        self._shape = (len(self.guards), *self.guards[0]._shape)
        self.autoreset_mode = env.autoreset_mode  # read by TorchRL's GymWrapper

    def step(self, actions):
        actions = np.asarray(actions)
        if actions.shape != self._shape or not _in_bounds(actions, self.low, self.high, self._bounded):
            self._reject(actions)
        obs, reward, terminated, truncated, info = self.env.step(actions)
        if not (np.isfinite(obs).all() and np.isfinite(reward).all()):
            finite = np.isfinite(obs).reshape(len(obs), -1).all(-1) & np.isfinite(reward)
            for index in np.flatnonzero(~finite):
                truncated[index] = self.guards[index]._non_finite(obs[index], reward[index]) or truncated[index]
        return obs, reward, terminated, truncated, info

    def _reject(self, actions: np.ndarray) -> None:
        if actions.shape != self._shape:
            self.guards[0]._fail(
                ActionError(f"actions of shape {actions.shape} from worker {self.guards[0].worker}; its envs take {self._shape}")
            )
        for guard, action in zip(self.guards, actions):
            if not _in_bounds(action, guard.low, guard.high, guard._bounded):
                guard._reject(action)


def read_faults(fault_dir: Path, worker: int) -> list[dict]:
    """The faults a worker reported (one per crashed process), oldest first, removed once read."""
    faults = []
    for path in sorted(Path(fault_dir).glob(f"worker-{worker}-*.json"), key=os.path.getmtime):
        faults.append(json.loads(path.read_text()))
        path.unlink()
    return faults


def die_with_parent(parent_pid: int) -> None:
    """Ask Linux to SIGKILL this worker when the learner process dies, even by SIGKILL."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the workers notice the closed pipe instead
        return
    if os.getppid() != parent_pid:  # the learner died before the request took effect
        os._exit(1)
