"""The training loop: collectors insert, the rate limiter admits updates, the weights go out.

``TrainingRun.run()`` is the loop, in named steps:

    for each batch a worker has written into the shared buffer:
        count_batch  count its frames, read its returns and policy lag
        train_due    the updates the rate limiter admits (a weight push every publish_every)
        release      raise the workers' insert gate to what the updates consumed
        periodic     log, evaluate, checkpoint when due (``periodic.py``)
    recover(failure)   a worker failed: restart the workers, or end the run
    finish()           the updates still owed, a final evaluation and checkpoint, the summary

Collectors cannot run ahead: each worker claims its next batch from the gate, which allows at
most two batches per worker beyond the ratio and nothing past ``total_frames`` (rounded up to
whole batches). The run folder's claim and what a resume must keep are in ``run_folder.py``,
the signals in ``signals.py``, the counters and the session's measurements in ``run_stats.py``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import random
import shutil
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl.record.loggers import TensorboardLogger
from tqdm import tqdm

from collectors.envs import CollectionShape, EnvInfo, Render, inspect_env, make_env
from collectors.processes import most_workers, startup_estimate_s
from collectors.publication import WeightPublisher, policy_lag
from collectors.rate_limiter import RateLimiter
from collectors.replay import BatchesAhead, WriteLockLost, anneal_beta, episode_returns, make_replay_buffer, written_since
from collectors.supervisor import WorkerFailure
from collectors.warm import start_method, warm_up
from collectors.workers import Workers, start_workers
from pipeline.builder import make_learner, make_loss, make_worker_policy
from pipeline.checkpoint import Checkpoint, Checkpointer, UnsafeCheckpoint, restore_buffer, set_rng_state
from pipeline.config import ConfigError, TrainConfig
from pipeline.learner import check_writes_priority, inductor_cache_dir
from pipeline.machine import compiled_marker, cores as machine_cores
from pipeline.periodic import Checkpoints, Evaluator, TrainLog, restore_learner
from pipeline.run_folder import check_buffer_fits, check_only_run_files, claimed, default_run_dir, frames_lost, strict_json
from pipeline.run_stats import Progress, SessionStats
from pipeline.signals import StopSignals, Terminated
from pipeline.threads import ThreadTuner
from pipeline.versions import STACK, package_versions
from pipeline.video import TENSORBOARD_SIZE, VideoError, check_renders, require_extra

log = logging.getLogger("offpolicy")

__all__ = ["TrainingRun", "strict_json", "train"]


def train(cfg: TrainConfig) -> dict:
    """Run (or resume) one training job; returns the summary written to RUN_DIR/summary.json
    (where the file has ``null`` for a figure never measured, the dict has NaN).

    Args:
        cfg: the job, as ``pipeline.config.compose`` builds and validates it; ``cfg.resume`` names
            a run folder to continue (its latest checkpoint that verifies), ``cfg.run_dir`` a new one.

    Raises:
        ConfigError: a setting or run folder that cannot start, before any worker starts.
    """
    process = cfg.collector.backend != "ray"
    # The whole run in the workers' start method: the locks and queues it shares with them are
    # made in that context (multiprocessing refuses others).
    with start_method(cfg.collector.start_method) if process else contextlib.nullcontext():
        if process:
            warm_up(cfg.collector.start_method)  # its imports run while the learner builds its parts
        info = inspect_env(cfg.env, cfg.env_kwargs)
        for said in (getattr(cfg, "preset_choice", ""), getattr(cfg, "machine_choice", "")):
            if said:
                log.info(said)
        if process:
            _check_startup(cfg.collector.workers, cfg.collector.batch_timeout_s, cfg.collector.start_method)
        threads = torch.get_num_threads()
        try:
            if process:
                return _train(cfg, info)
            from collectors.ray_workers import ray_runtime

            cpus = cfg.ray.num_cpus or math.ceil(cfg.collector.workers * cfg.ray.cpus_per_worker)
            with ray_runtime(cfg.ray.address, cpus):
                return _train(cfg, info)
        finally:
            torch.set_num_threads(threads)  # the learner's (and TorchRL's) changes end with the run


def _check_startup(workers: int, timeout: float, start: str) -> None:
    """Workers that could not all start within ``timeout`` would only time out and restart:
    refused before any starts."""
    cores = machine_cores()
    needed = startup_estimate_s(workers, cores, start)
    if needed > timeout:
        raise ConfigError(
            f"collector.workers: {workers} workers take about {needed:.0f} s to start ({start}) on {cores} cores, "
            f"past collector.batch_timeout_s={timeout:g}; use at most {most_workers(timeout, cores, start)} workers "
            "(or collector.envs_per_worker for more envs), or raise collector.batch_timeout_s"
        )


def _train(cfg: TrainConfig, info: EnvInfo) -> dict:
    run_dir = Path(cfg.resume or cfg.run_dir or default_run_dir(cfg))
    resumed = None
    if cfg.resume:  # before the folder is touched: a resume that cannot start changes nothing
        try:
            resumed = Checkpointer(run_dir / "checkpoints").load_latest()
        except (FileNotFoundError, UnsafeCheckpoint) as err:
            raise ConfigError(f"resume: {err}") from None
        check_buffer_fits(resumed.buffer, cfg.replay)
    created = not run_dir.exists()
    if resumed is None and not created:  # before the claim writes its lock file into the folder
        check_only_run_files(run_dir)
    with claimed(run_dir):
        if resumed is None and Checkpointer(run_dir / "checkpoints").complete():
            raise ConfigError(
                f"run_dir: {str(run_dir)!r} holds a run already; resume={run_dir} continues it, "
                "or give a new run_dir"
            )
        try:
            summary = TrainingRun(cfg, info, run_dir, resumed).run()
        except ConfigError:  # a loss that cannot be built from these settings: no run to keep
            if created:
                shutil.rmtree(run_dir, ignore_errors=True)
            raise
    failures = summary["worker_failures"]
    if created and summary["exit_code"] and failures and all(f["startup"] for f in failures) and not summary["frames"]:
        # Its workers never started: a folder with nothing to resume or evaluate is not kept.
        shutil.rmtree(run_dir, ignore_errors=True)
        summary["run_dir"] = summary["checkpoint"] = None
    return summary


class TrainingRun:
    """One session of a run over its folder: the parts built from the config, then ``run()``.

    Args:
        cfg: the validated job.
        info: the env's sizes and action spec, read once from a probe.
        run_dir: the claimed run folder.
        resumed: the checkpoint a resume continues from (None: a new run).
    """

    def __init__(self, cfg: TrainConfig, info: EnvInfo, run_dir: Path, resumed: Checkpoint | None):
        _seed(cfg.seed)
        self.cfg, self.run_dir = cfg, run_dir
        self.learner = make_learner(cfg, make_loss(cfg, info))
        self.publisher = WeightPublisher(self.learner.loss.actor_network_params, make_worker_policy(cfg, info, self.learner))
        replay = cfg.replay
        self.replay_buffer = make_replay_buffer(
            replay.capacity, cfg.algo.batch_size * replay.sample_ahead, run_dir / "buffer",
            lock_timeout=cfg.collector.timeout_s, n_step=replay.n_step,
            priorities=dict(alpha=replay.alpha, beta=replay.beta, eps=replay.eps) if replay.prioritized else None,
        )
        if replay.prioritized:
            check_writes_priority(self.learner.loss, probe_batch(cfg.env, cfg.env_kwargs))
        self.sampler = BatchesAhead(self.replay_buffer, cfg.algo.batch_size, self.learner.device)
        self.progress, self.lost_on_resume = Progress(), 0
        if resumed is not None:
            self.progress = _restore(resumed, self.learner, self.replay_buffer, self.publisher)
            if self.progress.frames >= cfg.total_frames:
                log.warning("the run is at %d frames, total_frames=%d: nothing left to collect (raise total_frames "
                            "to train on)", self.progress.frames, cfg.total_frames)
            self.lost_on_resume = frames_lost(run_dir / "insert_gate", self.progress.frames)
        # Saved once the checkpoint is restored: a resume refused on a setting keeps the run's own.
        OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
        self.limiter = RateLimiter(
            self.replay_buffer, run_dir / "insert_gate", ratio=cfg.utd_ratio,
            min_frames=max(cfg.init_random_frames, cfg.algo.batch_size), total_frames=cfg.total_frames,
            workers=cfg.collector.workers, frames_per_batch=cfg.collector.frames_per_batch,
            frames=self.progress.frames, updates=self.learner.updates,
        )
        eval_env = make_env(cfg.env, cfg.eval_episodes, render=_video_render(cfg), env_kwargs=cfg.env_kwargs)
        logger = TensorboardLogger(exp_name="tb", log_dir=str(run_dir))
        shutil.rmtree(run_dir / "faults", ignore_errors=True)
        (run_dir / "faults").mkdir()
        self.threads = cfg.threads or torch.get_num_threads()
        # threads=0 adapts between 1 and the process's count; a GPU learner keeps its own.
        adaptive = not cfg.threads and self.learner.device.type == "cpu" and self.threads > 1
        self.tuner = ThreadTuner([self.threads, 1] if adaptive else [self.threads])
        log.info("learner threads: %s", f"measured, 1 to {self.threads} (threads=N fixes it)" if adaptive else self.threads)
        self.stats = SessionStats(self.progress.frames, self.learner.updates, cfg.total_frames)
        self.wall_before = self.progress.wall_time_s
        self.train_log = TrainLog(cfg.logger.log_every, self.progress, self.stats, logger)
        self.evaluator = Evaluator(cfg, self.progress, logger, self.publisher, eval_env, info.max_episode_steps or 1000,
                                   self._wall_time_s)
        self.checkpoints = Checkpoints(cfg.checkpoint_every, self.progress, run_dir / "checkpoints", self.replay_buffer,
                                       self.limiter, self.learner, self.publisher)
        self.written = self.replay_buffer.write_count  # the frames read for returns and lag so far
        self.compile_started: float | None = None  # when compile_ahead started (0: nothing to compile)
        self.workers: Workers | None = None  # started at the loop's top, and again after a failure
        self.stop = StopSignals()
        self.exit_code, self.error = 0, ""
        self.sampled_batch = None  # the last batch trained on: its age is logged

    def run(self) -> dict:
        """Train to ``total_frames``, or until a signal or a failure the workers cannot survive;
        returns the summary."""
        cfg, progress = self.cfg, self.progress
        self.bar = tqdm(total=cfg.total_frames, initial=progress.frames, disable=not cfg.logger.progress, unit="frame")
        with self.stop:
            try:
                # Updates a stopped run still owed for its last frames come first: the gate would
                # hold the workers back until they are done, and no batch would come to do them.
                for _ in range(self.limiter.updates_due(progress.frames, self.learner.updates)):
                    with self.stop.deferred():
                        self._update(self._sample())
                self.limiter.release(self.learner.updates)
                while progress.frames < cfg.total_frames and not self.limiter.all_in():
                    try:
                        self._drive_workers()
                    except WorkerFailure as failure:
                        if not self.recover(failure):
                            break
            except (KeyboardInterrupt, Terminated):
                self.exit_code = self.stop.code
            finally:
                self.stop.armed = False  # from here on a signal is noted: the shutdown and checkpoint finish
                self.bar.close()
                self.limiter.close()
                if self.workers is not None:
                    self.workers.shutdown()
            return self.finish()

    def _drive_workers(self) -> None:
        """Start the workers if none run, then take their batches: collect, train, release, log."""
        if self.workers is None:
            self.workers = self._start_workers()
        for _ in self.workers.batches():
            self.stop.check()
            self.count_batch()
            self.train_due()
            self.limiter.release(self.learner.updates)
            self.periodic()
            if self.progress.frames >= self.cfg.total_frames:
                break

    def _start_workers(self) -> Workers:
        """TorchRL's collector leaves the learner cores − workers threads when it starts, as if
        the workers were always busy; under the rate limiter they mostly wait, so the learner's
        own count is set back after."""
        cfg, frames = self.cfg, self.progress.frames
        shape = CollectionShape(
            cfg.collector.workers, cfg.collector.envs_per_worker, cfg.collector.frames_per_batch, cfg.collector.sync,
            init_random_frames=max(0, cfg.init_random_frames - frames), seed=cfg.seed + frames,
            non_finite=cfg.collector.non_finite, nice=cfg.collector.nice, share_model=cfg.collector.share_model,
            n_step=cfg.replay.n_step, gamma=cfg.algo.gamma, start_method=cfg.collector.start_method,
        )
        workers = start_workers(
            cfg.collector.backend, cfg.env, self.publisher.policy, self.replay_buffer, self.limiter.gate, shape,
            fault_dir=self.run_dir / "faults", timeout=cfg.collector.timeout_s, batch_timeout=cfg.collector.batch_timeout_s,
            finished=self._release_when_all_in, cpus_per_worker=cfg.ray.cpus_per_worker, env_kwargs=cfg.env_kwargs,
        )
        self.tuner.apply()
        return workers

    def _release_when_all_in(self) -> bool:
        """Every frame is in; the workers still waiting at the gate are then let go, to stop."""
        if not self.limiter.all_in():
            return False
        self.limiter.close()
        return True

    def count_batch(self) -> None:
        """Count the batch's frames; read the returns and policy lag of the frames written since;
        at the first frames, start the update's compilation ahead."""
        new_frames = self.limiter.frames - self.progress.frames
        self.stats.batch_arrived()
        if self.compile_started is None:
            self._compile_ahead()
        fresh, self.written = self.workers.on_buffer(partial(written_since, self.replay_buffer, self.written))
        if fresh is not None:
            self.stats.train_returns += episode_returns(fresh)
            self.stats.lags.append(policy_lag(fresh, self.publisher.version))
        self.progress.frames += new_frames

    def _compile_ahead(self) -> None:
        """At the first batch, the update compiled on a batch of it in the background: the
        workers go on collecting the warm-up frames meanwhile (``Learner.compile_ahead``)."""
        if not self.learner.compiles_ahead:
            self.compile_started = 0.0
            return
        if not len(self.replay_buffer):  # n-step windows still open: the next batch brings frames
            return
        self.learner.compile_ahead(self.workers.on_buffer(self.replay_buffer.sample)[: self.cfg.algo.batch_size])
        self.compile_started = time.monotonic()
        log.info("compiling the update while the workers collect (Inductor's cache, reused by later "
                 "runs: %s)", inductor_cache_dir())

    def _wait_for_compilation(self) -> None:
        """The first update (or evaluation) waits for the compilation started ahead: worker
        failures are raised and signals taken meanwhile, as no update is under way."""
        if not self.learner.compiled(timeout=0):
            log.info("the first update waits for the compilation (%.0f s so far)", time.monotonic() - self.compile_started)
            while not self.learner.compiled(timeout=0.5):
                self.workers.check()
            log.info("compiled in %.0f s", time.monotonic() - self.compile_started)
        if self.compile_started and self.learner.compiled_update:
            self.compile_started = 0.0
            marker = compiled_marker(self.cfg)  # the next run's compile=null counts on the cache
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.touch()

    def train_due(self) -> None:
        """The updates the frames admit, each with the weights pushed every ``publish_every``."""
        learner = self.learner
        if self.limiter.updates_due(self.progress.frames, learner.updates):
            self._wait_for_compilation()
        for _ in range(self.limiter.updates_due(self.progress.frames, learner.updates)):
            self.stats.updating(learner.updates)
            with self.stop.deferred():
                self.sampled_batch = self.workers.on_buffer(self._sample)
                self._update(self.sampled_batch, self.workers.on_buffer)
                if learner.updates % self.cfg.publish_every == 0:
                    pushed = time.perf_counter()
                    self.workers.push(self.publisher.publish())
                    self.stats.push_ms.append(1000 * (time.perf_counter() - pushed))
            self.workers.check()
        self.progress.updates = learner.updates

    def _sample(self):
        anneal_beta(self.replay_buffer, self.cfg.replay.beta, self.progress.frames / self.cfg.total_frames)
        return self.sampler()

    def _update(self, batch, on_buffer=lambda fn: fn()) -> None:
        """One update; with prioritized replay, the batch's slots then take its td_error."""
        self.stats.meter.add(self.tuner.run(self.learner.update, batch))
        if self.cfg.replay.prioritized:
            on_buffer(partial(self.replay_buffer.update_tensordict_priority, batch))

    def periodic(self) -> None:
        """Rates, then the log, evaluation and checkpoint that are due, and the progress bar."""
        frames, updates = self.progress.frames, self.learner.updates
        rates = self.stats.measure(frames, updates, self.limiter.measured(frames, updates))
        if self.train_log.due(frames):
            self.train_log.run(frames, self.sampled_batch, self.publisher.version, len(self.replay_buffer))
        if self.evaluator.due(frames):
            self._evaluate()
        if self.checkpoints.due(frames):
            self.progress.wall_time_s = self._wall_time_s()
            self.workers.on_buffer(self.checkpoints.run)
        self.bar.update(frames - self.bar.n)
        self.bar.set_postfix(fps=f"{rates['env_frames_per_s']:.0f}", ups=f"{rates['updates_per_s']:.0f}",
                             eval=f"{self.progress.eval_return_mean:.1f}")

    def _evaluate(self) -> None:
        self._wait_for_compilation()  # its trace reads the exploration mode an evaluation sets
        self.evaluator.run(self.progress.frames)

    def _wall_time_s(self) -> float:
        """The run's wall time: its sessions before this one, and this one's so far."""
        return self.wall_before + time.monotonic() - self.stats.start

    def recover(self, failure: WorkerFailure) -> bool:
        """After a worker's failure: restart the workers with the current weights (True), or end
        the run (False) when the failure is fatal, the restarts are used up, or every frame is in.
        A signal that came first stops the run instead: TorchRL's start-up turns one that lands in
        it into an error of its own, which reads as the workers' failure."""
        self.stop.check()
        cfg, progress, stats = self.cfg, self.progress, self.stats
        if self.limiter.all_in():
            # Every frame is in, some not yet yielded: sync workers wait for a round that the
            # gate, at its cap, can no longer give them. The run is done.
            log.warning("%s, with all %d frames in the buffer: the run ends here", failure, cfg.total_frames)
            return False
        stats.failures.append({**failure.record(), "frames": progress.frames})
        trace = failure.fault["traceback"] if failure.fault else ""
        log.error("%s (run at %d frames)%s", failure, progress.frames, f"\n{trace}" if trace else "")
        if failure.fatal or stats.restarts == cfg.collector.max_worker_restarts:
            why = "" if failure.fatal else f" (after {stats.restarts} restarts, collector.max_worker_restarts)"
            self.exit_code, self.error = 1, f"{failure}{why}"
            return False
        self.publisher.publish()
        self._stop_for_restart()
        stats.restarts += 1
        log.warning("restarting the workers (%d of %d allowed) with policy version %d",
                    stats.restarts, cfg.collector.max_worker_restarts, self.publisher.version)
        return True

    def _stop_for_restart(self) -> None:
        """Stop what is left of the workers (None: they never started). The buffer's data stay;
        its write lock is new (a killed worker may hold the old one)."""
        self.limiter.close()
        if self.workers is not None:
            self.workers.kill()
            self.workers.shutdown(timeout=3.0)
        self.workers = None
        self.replay_buffer.share(True)
        self.limiter.restart()

    def finish(self) -> dict:
        """The updates the last frames still owe, a final evaluation and checkpoint, the summary."""
        progress, learner, stop = self.progress, self.learner, self.stop
        progress.frames = self.limiter.frames  # batches in flight at the stop were inserted too: the buffer is the truth
        clean = self.exit_code == 0 and not stop.code
        if clean:  # frames the loop never saw yielded still owe updates
            for _ in range(self.limiter.updates_due(progress.frames, learner.updates)):
                self._update(self._sample())
            progress.updates = learner.updates
        progress.wall_time_s = self._wall_time_s()
        if clean and self.evaluator.last != progress.frames:
            stop.armed = True  # the final evaluation may be cut short; the checkpoint after it is not
            try:
                self._evaluate()
            except (KeyboardInterrupt, Terminated):
                pass
            stop.armed = False
        self.exit_code = self.exit_code or stop.code
        try:
            final = self.checkpoints.run()
        except WriteLockLost:  # a worker stopped mid-write left the lock held; all workers are gone now
            self.replay_buffer.share(True)
            final = self.checkpoints.run()
        self.evaluator.close()
        (self.run_dir / "insert_gate").unlink()
        summary = self.summary(final)
        (self.run_dir / "summary.json").write_text(strict_json(summary, indent=2))
        self.train_log.close()
        return summary

    def summary(self, checkpoint: Path) -> dict:
        """What summary.json holds: the counters, the session's rates and failures, the outcome."""
        cfg, progress, learner = self.cfg, self.progress, self.learner
        stats = self.stats.summary()
        return {
            "algo": cfg.algo.name,
            "env": cfg.env,
            "loss": cfg.loss or type(learner.loss).__name__,
            "frames": progress.frames,
            "updates": learner.updates,
            "learner_threads": self.threads,
            "learner_threads_used": {str(count): n for count, n in sorted(self.tuner.used.items())},
            "wall_time_s": progress.wall_time_s,
            **{k: v for k, v in stats.items() if k not in ("worker_restarts", "worker_failures", *self.stats.timeline)},
            "eval_return_mean": progress.eval_return_mean,
            "eval_return_std": progress.eval_return_std,
            "eval_return_stderr": progress.eval_return_stderr,
            "eval_episodes": cfg.eval_episodes,
            "eval_seed": progress.eval_seed,
            "policy_version": self.publisher.version,
            "buffer_size": len(self.replay_buffer),
            "frames_lost_on_resume": self.lost_on_resume,
            "resumes": progress.resumes,
            "worker_restarts": stats["worker_restarts"],
            "worker_failures": stats["worker_failures"],
            **self.stats.timeline,
            "dropped_non_finite": self.replay_buffer.dropped.value,
            "exit_code": self.exit_code,
            "stopped_by": self.stop.name or None,
            "error": self.error,
            "run_dir": str(self.run_dir),
            "checkpoint": str(checkpoint),
            "versions": package_versions(*STACK),  # this session's: a resume may run under others
        }


def _video_render(cfg: TrainConfig) -> Render | None:
    """With ``logger.video``, evaluation envs that render, checked to render before any worker starts."""
    if not cfg.logger.video:
        return None
    try:
        require_extra("moviepy", "PIL")
        check_renders(cfg.env, TENSORBOARD_SIZE, cfg.env_kwargs)
    except VideoError as err:
        raise ConfigError(f"logger.{err}") from None  # "logger.video: ..."
    return Render(TENSORBOARD_SIZE)


def _restore(checkpoint: Checkpoint, learner, replay_buffer, publisher: WeightPublisher) -> Progress:
    state = checkpoint.state
    try:
        progress = Progress.from_state(state["progress"])
    except ValueError as err:
        raise ConfigError(f"checkpoint {checkpoint.path}: {err}") from None
    restore_learner(state["learner"], learner, publisher)
    restore_buffer(checkpoint, replay_buffer)  # no rows when the run stopped before its first batch
    set_rng_state(state["rng"])
    publisher.publish()
    progress.resumes += 1
    log.info("resumed from %s at %d frames, %d updates", checkpoint.path, progress.frames, learner.updates)
    return progress


def probe_batch(env_id: str, env_kwargs: dict | None = None, frames: int = 4):
    """A few transitions of random actions, shaped as the workers store them; the run's random
    streams are left as they were."""
    env = make_env(env_id, env_kwargs=env_kwargs)
    try:
        with torch.random.fork_rng(devices=[]):
            return env.rollout(frames, break_when_any_done=False)
    finally:
        env.close()


def _seed(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
