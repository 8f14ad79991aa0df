"""A trained run's actor, out of its folder through the one verified path that ``eval`` takes.

``load_run`` reads a run folder as untrusted data: its ``config.yaml`` composes (a module it
names is imported only if installed or vouched for by the caller), its checkpoint verifies
against its manifest and loads with ``weights_only``, and the learner takes the state only if
it has the run's layout. ``load_policy`` wraps the actor for code that knows nothing of TorchRL.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from collectors.envs import EnvError, EnvInfo, inspect_env
from collectors.publication import load_actor
from pipeline.builder import make_learner, make_loss
from pipeline.checkpoint import Checkpoint, CheckpointError, Checkpointer, UnsafeCheckpoint, verified
from pipeline.config import ConfigError, TrainConfig, compose
from pipeline.learner import Learner
from pipeline.run_stats import Progress


class RunError(ConfigError):
    """A folder that is not a run, or a checkpoint that cannot be used: one line, exit code 2,
    caught with every other ``ConfigError``."""


@dataclass
class TrainedRun:
    """A run folder's config, env sizes, and the learner as its checkpoint left it."""

    run_dir: Path
    cfg: TrainConfig
    info: EnvInfo
    learner: Learner
    checkpoint: Checkpoint

    def actor(self, device: str | torch.device = "cpu") -> TensorDictModuleBase:
        """A copy of the trained actor (a TorchRL module with its action spec), not the learner's own."""
        actor = copy.deepcopy(self.learner.loss.actor_network).cpu()
        load_actor(actor, self.learner.loss.actor_network_params)
        return actor.to(device).eval()


def load_run(run_dir: str | Path, checkpoint: str | Path | None = None, imports: tuple[str, ...] = (),
             with_buffer: bool = False, command: str = "eval") -> TrainedRun:
    """The run in ``run_dir`` at ``checkpoint`` (a ``step-N`` folder of it; None: the newest that
    verifies, a damaged one skipped for the one before). ``imports`` are the ``loss=`` and
    ``env=`` the caller vouches for, where the run's config names a module to import.

    Raises:
        RunError: not a run folder, no checkpoint that verifies, a named checkpoint damaged,
            a foreign or tampered checkpoint, or one of another loss layout or network size.
        ConfigError: a ``config.yaml`` that does not compose (as on the command line).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{command}: {str(run_dir)!r} " + ("is not a folder" if run_dir.exists() else "does not exist"))
    saved = run_dir / "config.yaml"
    if not saved.is_file():
        raise RunError(f"{command}: {str(run_dir)!r} is not a run folder (it has no config.yaml)")
    # The actor is built on the CPU, wherever and however the run trained: no compilation, no
    # CUDA graphs, no Ray (a run trained on Ray loads where Ray is absent).
    cfg = compose(["device=cpu", "compile=false", "cuda_graphs=false", "collector.backend=process", *imports], base=saved)
    try:
        if checkpoint is None:
            loaded = Checkpointer(run_dir / "checkpoints").load_latest(with_buffer=with_buffer)
        else:
            path = Path(checkpoint)
            path = path if path.is_absolute() or path.parent != Path(".") else run_dir / "checkpoints" / path
            if path.resolve().parent != (run_dir / "checkpoints").resolve() or not path.is_dir():
                raise RunError(f"{command}: checkpoint {str(checkpoint)!r} is not a step-N folder under {run_dir / 'checkpoints'}")
            loaded = verified(path, with_buffer=with_buffer)
    except (FileNotFoundError, UnsafeCheckpoint) as err:
        raise RunError(f"{command}: {err}") from None
    except CheckpointError as err:
        raise RunError(f"{command}: checkpoint {checkpoint} is damaged ({err})") from None
    try:
        Progress.from_state(loaded.state["progress"])
    except ValueError as err:
        raise RunError(f"{command}: checkpoint {loaded.path}: {err}") from None
    try:
        info = inspect_env(cfg.env, cfg.env_kwargs)
    except EnvError as err:
        raise RunError(str(err)) from None
    learner = make_learner(cfg, make_loss(cfg, info))
    try:
        learner.load_state_dict(loaded.state["learner"])
    except ConfigError as err:
        raise RunError(f"{command}: {err}") from None
    return TrainedRun(run_dir, cfg, info, learner, loaded)


class Policy:
    """The deterministic policy of a trained run: tanh of the mean for SAC, μ(s) for TD3 and DDPG.

    ``policy(observation)`` takes one observation or a batch (numpy or anything ``np.asarray``
    reads) and returns the action(s) as float32 numpy arrays in the env's bounds, computed on
    ``device`` by the same module, in the same float32, as the workers' and the evaluation's.
    ``policy.module`` is that module, a TorchRL ``TensorDictModule`` reading "observation" and
    writing "action", with ``policy.module.spec`` the action spec.
    """

    def __init__(self, module: TensorDictModuleBase, info: EnvInfo, run_dir: Path, checkpoint: Path,
                 device: str | torch.device = "cpu"):
        self.module = module
        self.device = torch.device(device)
        self.env_id = info.env_id
        self.observation_shape = (info.obs_dim,)
        self.action_shape = tuple(info.action_spec.shape[-1:])
        self.action_low = info.action_spec.space.low.cpu().numpy()
        self.action_high = info.action_spec.space.high.cpu().numpy()
        self.run_dir, self.checkpoint = run_dir, checkpoint

    def __call__(self, observation) -> np.ndarray:
        obs = torch.as_tensor(np.asarray(observation), dtype=torch.float32, device=self.device)
        if obs.ndim == 0 or tuple(obs.shape[-1:]) != self.observation_shape:
            raise ValueError(f"observation of shape {tuple(obs.shape)}; {self.env_id} takes {self.observation_shape} "
                             f"or a batch of them (N, {self.observation_shape[0]})")
        return self.act(obs).cpu().numpy()

    @torch.no_grad()
    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """The action(s) for a float32 tensor of observation(s), as a tensor on ``device``."""
        td = TensorDict({"observation": observation}, batch_size=observation.shape[:-1], device=self.device)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.module(td).get("action")

    def __repr__(self) -> str:
        return f"Policy({self.env_id}, {self.checkpoint}, device={self.device})"


def load_policy(run_dir: str | Path, checkpoint: str | Path | None = None, device: str | torch.device = "cpu",
                imports: tuple[str, ...] = ()) -> Policy:
    """The deterministic policy of ``run_dir``'s checkpoint (None: the newest that verifies), on
    ``device``, loaded as ``offpolicy eval`` loads it (``load_run``)."""
    run = load_run(run_dir, checkpoint, imports, command="load_policy")
    return Policy(run.actor(device), run.info, run.run_dir, run.checkpoint.path, device)
