"""Environment factories: TorchRL ``GymWrapper`` around gymnasium envs (a vector env when batched)."""

from __future__ import annotations

import importlib
import inspect
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Unbounded
from torchrl.data.utils import torch_to_numpy_dtype_dict
from torchrl.envs import EnvBase, GymWrapper, InitTracker, TransformedEnv

from collectors.errors import described
from collectors.guard import EnvGuard, VectorEnvGuard, die_with_parent
from collectors.mujoco_log import gym_make


class EnvError(ValueError):
    """An env id this pipeline cannot train on, reported in one line before any worker starts."""


@dataclass(frozen=True)
class EnvInfo:
    """What the learner needs to size its networks, read once from a probe env."""

    env_id: str
    obs_dim: int
    action_spec: Bounded
    max_episode_steps: int | None


@dataclass(frozen=True)
class WorkerSpec:
    """Who a worker's envs are, for their guards: its index, where faults go, the NaN policy; the
    pid of the process that starts it, whose death kills it (the learner, or the fork server
    the learner runs: ``collectors/warm.py``; a Ray actor has none: 0) and the learner's own
    (0: that same process); the niceness it takes, and its own random seed (for the warm-up's
    uniform actions and the exploration noise), without which forked workers would draw the
    same numbers as their siblings; and the learner's environment variables, which a forked worker
    would otherwise take from the fork server as it was when the server started."""

    worker: int
    fault_dir: Path
    non_finite: str = "stop"
    parent_pid: int = 0
    nice: int = 0
    share_model: bool = True
    learner_pid: int = 0
    seed: int | None = None
    environ: dict[str, str] | None = None


@dataclass(frozen=True)
class Render:
    """Envs that render ``rgb_array`` frames: MuJoCo's at ``size`` (width, height; None: the
    env's own), other envs at their own size."""

    size: tuple[int, int] | None = None

    def make(self, env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> gym.Env:
        kwargs = dict(env_kwargs or {}, render_mode="rgb_array")
        if self.size is not None:
            try:
                return gym_make(env_id, **kwargs, width=self.size[0], height=self.size[1])
            except TypeError:  # an env whose constructor takes no frame size
                pass
        return gym_make(env_id, **kwargs)


@dataclass(frozen=True)
class CollectionShape:
    """What the workers of any backend collect: how many, over how many envs each, in batches of
    ``frames_per_batch`` per worker, with ``init_random_frames`` uniform ones first; transitions
    of ``n_step`` steps, discounted by ``gamma``."""

    workers: int
    envs_per_worker: int
    frames_per_batch: int
    sync: bool
    init_random_frames: int
    seed: int
    non_finite: str = "stop"
    nice: int = 0
    share_model: bool = True
    n_step: int = 1
    gamma: float = 1.0
    start_method: str = "forkserver"


def make_env(
    env_id: str, num_envs: int = 1, worker: WorkerSpec | None = None, episode_starts: bool = False,
    render: Render | None = None, env_kwargs: Mapping[str, Any] | None = None,
) -> EnvBase:
    """One TorchRL env (a ``ReturnGymWrapper``); ``num_envs`` > 1 steps a gymnasium sync vector
    env of that size inside it. ``env_kwargs`` go to each gymnasium env's constructor, as
    ``gymnasium.make(env_id, **env_kwargs)`` passes them.

    ``episode_starts`` adds TorchRL's ``InitTracker`` ("is_init"), for a policy with state to
    reset, such as Ornstein-Uhlenbeck noise; the others skip its cost (a fifth of a one-env step
    here). In a worker, each gymnasium env is wrapped in an ``EnvGuard``, and a vector env in a
    ``VectorEnvGuard`` that checks the batch. The MuJoCo envs of a vector env share one model
    (``share_mujoco_model``) unless ``worker.share_model`` is false. ``render`` builds the envs
    with ``render_mode="rgb_array"`` (for videos of the evaluation).
    """
    if worker is not None and worker.parent_pid and os.getpid() != (worker.learner_pid or worker.parent_pid):
        # in the worker (TorchRL builds one env in the learner too)
        die_with_parent(worker.parent_pid)
        if worker.nice > os.getpriority(os.PRIO_PROCESS, 0):  # lowering it back would need privileges
            os.setpriority(os.PRIO_PROCESS, 0, worker.nice)
        if worker.seed is not None:
            torch.manual_seed(worker.seed)
            np.random.seed(worker.seed % 2**32)
        if worker.environ is not None:
            os.environ.clear()
            os.environ.update(worker.environ)
    if num_envs > 1:
        envs = [_make_gym(env_id, env_kwargs, worker, index, render) for index in range(num_envs)]
        if worker is None or worker.share_model:
            share_mujoco_model(envs)
        # In-process stepping: TorchRL's GymEnv(num_envs=...) would start an AsyncVectorEnv, a
        # subprocess per env inside each worker.
        vector = gym.vector.SyncVectorEnv(
            [partial(_itself, env) for env in envs], autoreset_mode=gym.vector.AutoresetMode.DISABLED
        )
        env = ReturnGymWrapper(vector if worker is None else VectorEnvGuard(vector))
    else:
        env = ReturnGymWrapper(_make_gym(env_id, env_kwargs, worker, 0, render))
    return TransformedEnv(env, InitTracker()) if episode_starts else env


class ReturnGymWrapper(GymWrapper):
    """TorchRL's ``GymWrapper`` that also does what ``DoubleToFloat`` and ``RewardSum`` would.

    float64 observations (MuJoCo's) come out as float32, for the float32 networks, and
    "episode_reward" carries each env's running return, so the learner reads training returns
    off the buffer. Both are done inside one ``_step``: as transforms, the ``TransformedEnv``
    around the env cloned and completed the step's TensorDict once more, a tenth of a worker's
    rollout at 16 envs (``docs/results/collection-wrapper-2026-12-18.md``). The step reads the
    outputs of a flat Box env directly (``inspect_env`` accepts no other); with an info reader or a frame skip it
    takes TorchRL's own step. The running return is the env's state, as the gymnasium env's
    is: a step continues the env's latest episode, whatever "episode_reward" its input holds.
    """

    def _make_specs(self, env: gym.Env, batch_size=None) -> None:
        super()._make_specs(env, batch_size)
        observation = self.observation_spec["observation"]
        if observation.dtype == torch.float64:
            self.observation_spec["observation"] = observation = observation.to(torch.float32)
        self._observation_dtype = torch_to_numpy_dtype_dict[observation.dtype]
        self.observation_spec["episode_reward"] = Unbounded(shape=(*self.batch_size, 1), device=self.device)
        self._return = torch.zeros(*self.batch_size, 1)  # on the CPU, with the gymnasium env's outputs

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.info_dict_reader or self.wrapper_frame_skip > 1:
            out = super()._step(tensordict)
            self._return = self._return + out.get("reward").cpu()
            return self._with_cast_and_return(out)
        action = self.read_action(tensordict.get("action"))
        obs, reward, terminated, truncated, _ = self._env.step(action)
        shape = self._return.shape
        reward = torch.as_tensor(reward, dtype=torch.float32).reshape(shape)
        terminated = torch.as_tensor(terminated).reshape(shape)
        truncated = torch.as_tensor(truncated).reshape(shape)
        self._return = self._return + reward
        out = {
            "observation": torch.from_numpy(np.array(obs, dtype=self._observation_dtype)),
            "reward": reward,
            "terminated": terminated,
            "truncated": truncated,
            "done": terminated | truncated,
            "episode_reward": self._return,
        }
        out = TensorDict._new_unsafe(out, batch_size=self.batch_size)
        return out if self.device is None else out.to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        out = super()._reset(tensordict, **kwargs)
        if reset is None:
            self._return = torch.zeros_like(self._return)
        else:
            self._return = self._return.masked_fill(reset.reshape(self._return.shape).cpu(), 0.0)
        return self._with_cast_and_return(out)

    def _with_cast_and_return(self, out: TensorDictBase) -> TensorDictBase:
        """TorchRL's own step or reset output, with the observation cast and the running return."""
        out.set("observation", out.get("observation").to(self.observation_spec["observation"].dtype))
        return out.set("episode_reward", self._return)


def share_mujoco_model(envs: list[gym.Env]) -> int:
    """Point the MuJoCo envs of one worker at the first one's ``MjModel``, each with its own
    ``MjData``; returns how many now share it.

    One model, many data is how MuJoCo runs simulations side by side. ``gym.make`` loads a model
    per env, and many of them stepped in turn miss the caches
    (``docs/results/component-costs-2026-12-13-to-15.md`` has the figures). Only a model equal
    byte for byte to the first is replaced, so envs built differently keep theirs; an env that changes its model
    while it runs (domain randomization) needs ``collector.share_model=false``. MuJoCo's Python
    bindings before 3.5 have no ``mj_copyData``: there each env keeps its own model.
    """
    first = envs[0].unwrapped
    if not isinstance(first, MujocoEnv):
        return 0
    if not hasattr(mujoco, "mj_copyData"):
        return 1
    model, reference = first.model, _model_bytes(first.model)
    shared = 1
    for env in envs[1:]:
        sim = env.unwrapped
        if type(sim) is not type(first) or not np.array_equal(_model_bytes(sim.model), reference):
            continue
        data = mujoco.MjData(model)
        mujoco.mj_copyData(data, model, sim.data)  # whatever the env set up in its own data
        sim.model, sim.data = model, data
        renderer = getattr(sim, "mujoco_renderer", None)
        if renderer is not None:
            renderer.model, renderer.data = sim.model, sim.data
        shared += 1
    return shared


def _model_bytes(model: mujoco.MjModel) -> np.ndarray:
    buffer = np.empty(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer


def _itself(env: gym.Env) -> gym.Env:
    return env


def _make_gym(
    env_id: str, env_kwargs: Mapping[str, Any] | None, worker: WorkerSpec | None, index: int, render: Render | None = None
) -> gym.Env:
    env = gym_make(env_id, **(env_kwargs or {})) if render is None else render.make(env_id, env_kwargs)
    if worker is None:
        return env
    return EnvGuard(env, worker.worker, index, worker.fault_dir, worker.non_finite)


def env_factory(
    env_id: str, num_envs: int = 1, worker: WorkerSpec | None = None, episode_starts: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
):
    """A picklable constructor for the worker processes."""
    return partial(make_env, env_id, num_envs, worker, episode_starts, env_kwargs=dict(env_kwargs or {}))


def reads_episode_starts(policy) -> bool:
    """Whether ``policy`` reads TorchRL's episode-start flag, so that its envs must write it.

    TorchRL's OU module reads "is_init" without listing it among its ``in_keys``: its
    ``is_init_key`` attribute is what tells.
    """
    modules = policy.modules() if isinstance(policy, torch.nn.Module) else ()
    return "is_init" in getattr(policy, "in_keys", ()) or any(getattr(m, "is_init_key", None) for m in modules)


def inspect_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> EnvInfo:
    """Check that ``env_id`` exists, makes with ``env_kwargs`` and has a flat Box observation
    and a Box action space.

    ``package.module:EnvName-v0`` imports the module that registers the env first, as
    ``gymnasium.make`` does. An argument that a constructor without ``**kwargs`` does not take
    is named before the env is made (one passed on through ``**kwargs``, as MuJoCo's envs do, is
    refused by ``gymnasium.make`` in its own words); a value the env cannot use, by a reset and a
    step. ``max_episode_steps`` is ``gymnasium.make``'s own, and the step limit the run reads.
    """
    env_kwargs = dict(env_kwargs or {})
    module, _, name = env_id.rpartition(":")
    try:
        if module:
            importlib.import_module(module)
        spec = gym.spec(name)
    except ImportError as err:
        raise EnvError(f"env: cannot import {module!r} for {env_id!r} ({err})") from None
    except gym.error.Error as err:
        raise EnvError(f"env: unknown gymnasium id {env_id!r} ({str(err).splitlines()[0]})") from None
    _check_arguments(env_id, spec, env_kwargs)
    # gymnasium warns that an old version is out of date before it fails to make it: the error
    # alone names the culprit in one line, and a warning of an env that is made is shown as before.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            probe = gym_make(env_id, **env_kwargs)
        except (ImportError, gym.error.Error) as err:  # a missing extra (Box2D, jax), a moved env
            raise EnvError(f"env: cannot make {env_id!r} ({described(err)})") from None
        except Exception as err:  # an argument's value the constructor refuses
            if not env_kwargs:
                raise
            raise EnvError(f"env_kwargs: {env_id!r} does not make with {env_kwargs} ({described(err)})") from None
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    try:
        obs_space, act_space = probe.observation_space, probe.action_space
        max_episode_steps = probe.spec.max_episode_steps if probe.spec is not None else spec.max_episode_steps
        if env_kwargs:
            _step_once(env_id, probe, env_kwargs)
    finally:
        probe.close()
    if not isinstance(act_space, gym.spaces.Box):
        raise EnvError(
            f"env: {env_id!r} has a {type(act_space).__name__} action space; accepted: Box (continuous)"
        )
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise EnvError(f"env: {env_id!r} has observation space {obs_space}; accepted: a flat Box")
    env = make_env(env_id, env_kwargs=env_kwargs)
    try:
        action_spec = env.action_spec
    finally:
        env.close()
    return EnvInfo(env_id, int(obs_space.shape[0]), action_spec, max_episode_steps)


#: ``gymnasium.make``'s own arguments, not the constructor's
MAKE_ARGUMENTS = ("max_episode_steps", "disable_env_checker")


def _check_arguments(env_id: str, spec, env_kwargs: dict) -> None:
    """``EnvError`` naming the first of ``env_kwargs`` that the env's constructor does not take
    (one that takes ``**kwargs`` takes any), and ``render_mode``, which the evaluation's videos
    choose."""
    if "render_mode" in env_kwargs:
        raise EnvError("env_kwargs.render_mode: the videos choose it (logger.video=true, offpolicy eval --video)")
    env_kwargs = {k: v for k, v in env_kwargs.items() if k not in MAKE_ARGUMENTS}
    if not env_kwargs or not isinstance(spec.entry_point, str):
        return
    try:
        creator = gym.envs.registration.load_env_creator(spec.entry_point)
        parameters = inspect.signature(creator).parameters.values()
    except (ImportError, AttributeError, TypeError, ValueError):  # cannot tell before making it
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        return
    names = [p.name for p in parameters if p.kind is not inspect.Parameter.VAR_POSITIONAL]
    for key in env_kwargs:
        if key not in names:
            raise EnvError(f"env_kwargs.{key}: {env_id!r} takes no such argument (it takes: {', '.join(names)})")


def _step_once(env_id: str, env: gym.Env, env_kwargs: dict) -> None:
    """A reset and one step of a uniform action: a value that makes but does not run is named here."""
    try:
        env.reset(seed=0)
        env.action_space.seed(0)
        _, reward, *_ = env.step(env.action_space.sample())
        float(reward)
    except Exception as err:
        raise EnvError(f"env_kwargs: {env_id!r} made with {env_kwargs} does not step ({described(err)})") from None
