"""The run's periodic work: the training log, the evaluation and the checkpoint.

Each is due once its period in frames has passed since it last ran. When it last ran is one of
the run's checkpointed counters (``Progress.last_*_frames``), so a resumed run keeps the
schedule its checkpoint left; ``TrainingRun`` asks each whether it is due after every batch.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from collectors.publication import WeightPublisher, policy_lag
from collectors.rate_limiter import RateLimiter
from pipeline.checkpoint import Checkpointer
from pipeline.config import ConfigError, TrainConfig
from pipeline.evaluation import EVAL_SEED, evaluate
from pipeline.learner import Learner
from pipeline.run_stats import Progress, SessionStats
from pipeline.video import TENSORBOARD_EVERY, TENSORBOARD_FRAMES, TENSORBOARD_SIZE, thumbnails


class Every:
    """Work due each time ``period`` frames have come since it last ran; the ``Progress`` field
    ``mark`` holds when that was."""

    mark = ""

    def __init__(self, period: int, progress: Progress):
        self.period, self.progress = period, progress

    @property
    def last(self) -> int:
        """The frames at which it last ran."""
        return getattr(self.progress, self.mark)

    def due(self, frames: int) -> bool:
        return frames - self.last >= self.period


class TrainLog(Every):
    """The update's scalars averaged since the last log, the rates, the policy lag, the buffer's
    size, the restarts and the training episodes' mean return, as ``train/`` and ``perf/`` scalars."""

    mark = "last_log_frames"

    def __init__(self, period: int, progress: Progress, stats: SessionStats, logger):
        super().__init__(period, progress)
        self.stats, self.logger = stats, logger

    def due(self, frames: int) -> bool:
        """Only with updates to average: none while the workers collect the warm-up frames."""
        return bool(self.stats.meter.sums) and super().due(frames)

    def run(self, frames: int, sampled: TensorDictBase, version: int, buffer_size: int) -> None:
        """``sampled`` is the last batch trained on: its age is in publications before ``version``."""
        stats, scalar = self.stats, self.logger.log_scalar
        self.progress.last_log_frames = frames
        lag = {"policy_lag": stats.lags[-1] if stats.lags else 0.0, "sample_age": policy_lag(sampled, version)}
        for key, value in stats.meter.pop_means().items():
            scalar(f"train/{key}", value, step=frames)
        for key, value in stats.rates.items():
            scalar(f"perf/{key}", value, step=frames)
        for key, value in lag.items():
            scalar(f"train/{key}", value, step=frames)
        scalar("train/buffer_size", buffer_size, step=frames)
        scalar("train/worker_restarts", stats.restarts, step=frames)
        if stats.train_returns:
            scalar("train/episode_return", sum(stats.train_returns) / len(stats.train_returns), step=frames)
            stats.train_returns.clear()

    def close(self) -> None:
        self.logger.experiment.flush()
        self.logger.experiment.close()


class Evaluator(Every):
    """Deterministic episodes of the current weights on envs of its own.

    The same seeds at every evaluation, recorded: ``offpolicy eval`` of the checkpoint written
    with it draws the same episodes, and gets the same figure.

    Args:
        wall_time: the run's wall time so far, logged beside each figure.
    """

    mark = "last_eval_frames"

    def __init__(self, cfg: TrainConfig, progress: Progress, logger, publisher: WeightPublisher, env: EnvBase,
                 max_steps: int, wall_time: Callable[[], float]):
        super().__init__(cfg.eval_every, progress)
        self.logger, self.publisher, self.env, self.max_steps, self.wall_time = logger, publisher, env, max_steps, wall_time
        self.policy = copy.deepcopy(publisher.policy)  # loaded at each evaluation, never pushed
        self.seed, self.video = cfg.seed + EVAL_SEED, cfg.logger.video

    def run(self, frames: int) -> None:
        progress, scalar = self.progress, self.logger.log_scalar
        self.publisher.load_into(self.policy.module[0])
        result = evaluate(self.policy, self.env, self.max_steps, seed=self.seed, record=int(self.video),
                          every=TENSORBOARD_EVERY, max_frames=TENSORBOARD_FRAMES)
        progress.eval_return_mean, progress.eval_return_std = result.mean, result.std
        progress.eval_return_stderr, progress.eval_seed = result.stderr, self.seed
        progress.last_eval_frames = frames
        scalar("eval/return_mean", result.mean, step=frames)
        scalar("eval/return_std", result.std, step=frames)
        scalar("eval/wall_time_s", self.wall_time(), step=frames)
        if self.video and result.frames[0]:
            clip = torch.from_numpy(thumbnails(result.frames[0], TENSORBOARD_SIZE)).permute(0, 3, 1, 2)
            self.logger.log_video("eval/video", clip.unsqueeze(0), step=frames, fps=result.fps)

    def close(self) -> None:
        self.env.close()


class Checkpoints(Every):
    """The learner, the counters and the buffer under ``root/step-N``, N the frames in the buffer."""

    mark = "last_checkpoint_frames"

    def __init__(self, period: int, progress: Progress, root: Path, replay_buffer, limiter: RateLimiter,
                 learner: Learner, publisher: WeightPublisher):
        super().__init__(period, progress)
        self.checkpointer, self.replay_buffer, self.limiter = Checkpointer(root), replay_buffer, limiter
        self.learner, self.publisher = learner, publisher

    def run(self) -> Path:
        """Written under the buffer's write lock: no worker writes while the buffer is copied, so the
        frame counter and the stored frames agree."""
        with self.replay_buffer.write_lock:
            frames = self.limiter.frames
            self.progress.last_checkpoint_frames = frames
            # The loop's own frame count stays: frames inserted since its last batch still owe their
            # updates. The update count is the learner's: a signal may land between two updates.
            saved = {**asdict(self.progress), "frames": frames, "updates": self.learner.updates}
            learner = {**self.learner.state_dict(), "version": self.publisher.version}
            return self.checkpointer.save(frames, {"learner": learner, "progress": saved}, self.replay_buffer)


def restore_learner(state, learner: Learner, publisher: WeightPublisher) -> None:
    """A checkpoint's ``learner`` entry into the learner, and the version of the weights it had
    published into the publisher: the version is kept in that entry, as it always was."""
    learner.load_state_dict(state)
    if type(state.get("version")) is not int:
        raise ConfigError("checkpoint: its learner state is not of the form offpolicy writes")
    publisher.version = state["version"]
