"""The training loop: collectors insert, the rate limiter admits updates, the learner publishes.

    for each batch a worker has written into the shared buffer:
        frames += batch
        for each update the limiter admits:  learner.update(sample)  [publish every N]
        log / evaluate / checkpoint when due

        raise the workers' insert gate to what the updates have consumed, plus a tolerance

Collectors cannot run ahead: each worker claims its next batch from the gate, which allows at
most two batches per worker beyond the ratio and nothing past ``total_frames`` (rounded up to whole batches).
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import json
import logging
import math
import os
import random
import shutil
import signal
import time
from dataclasses import asdict, dataclass
from functools import partial
from datetime import datetime
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl.record.loggers import TensorboardLogger
from tqdm import tqdm

from collectors.envs import CollectionShape, EnvInfo, inspect_env, make_env
from collectors.factory import START_CPU_S, ProcessWorkers, make_collector, startup_estimate_s
from collectors.supervisor import WorkerFailure, started
from pipeline.buffer import BatchesAhead, WriteLockLost, anneal_beta, episode_returns, make_replay_buffer, written_since
from pipeline.builder import make_learner, make_loss, make_worker_policy
from pipeline.checkpoint import Checkpoint, Checkpointer, UnsafeCheckpoint, restore_buffer, set_rng_state
from pipeline.config import ConfigError, TrainConfig
from pipeline.evaluation import evaluate
from pipeline.learner import check_writes_priority, policy_lag
from pipeline.rate_limiter import InsertGate, SamplesPerInsert
from pipeline.threads import ThreadTuner

log = logging.getLogger("offpolicy")


class Terminated(BaseException):
    """SIGTERM or SIGHUP, raised in the main thread so that the loop ends like on Ctrl-C. Not an
    ``Exception``: code that catches those (dynamo's compiler does) lets it through."""


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP stop the run, from its first worker's start to its summary.

    While ``armed``, the first signal raises (``KeyboardInterrupt`` or ``Terminated``) and
    disarms; while disarmed, a signal is only noted, so that the workers' shutdown, the final
    checkpoint and the summary run to their end. ``code`` is the exit code it asks for.
    """

    CODES = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}

    def __init__(self):
        self.code, self.armed, self._previous = 0, True, {}
        self.name = ""  # the first signal's, for the line that says why the run stopped
        self._deferring, self._pending = False, None

    def __enter__(self) -> "StopSignals":
        for signum in self.CODES:
            self._previous[signum] = signal.signal(signum, self._on_signal)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def _on_signal(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if not self.armed:
            log.warning("%s: the run is stopping already; it ends after its final checkpoint", name)
            self.code, self.name = self.code or self.CODES[signum], self.name or name
            return
        self.armed, self.code, self.name = False, self.code or self.CODES[signum], name
        stop = KeyboardInterrupt() if signum == signal.SIGINT else Terminated(name)
        if self._deferring:
            self._pending = stop
            return
        raise stop

    @contextlib.contextmanager
    def deferred(self):
        """A signal in this block is raised at its end: an update (optimizer step, target
        update, counter) or a weight push is never cut midway, so a checkpoint written on a
        signal holds a learner whose state and counters agree."""
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False
            if self._pending is not None:
                pending, self._pending = self._pending, None
                raise pending

    def check(self) -> None:
        """Raise for a signal whose exception the code it landed in swallowed (a ``KeyboardInterrupt``
        in TorchRL's collector start-up did not stop the run)."""
        if self.code:
            raise Terminated(f"exit code {self.code}")


class StatsMeter:
    """Means of each update's scalars since the last log; sums stay on the device until read."""

    def __init__(self):
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = {}

    def add(self, stats) -> None:
        for key, value in stats.items():
            self.sums[key] = self.sums[key] + value if key in self.sums else value.clone()
            self.counts[key] = self.counts.get(key, 0) + 1

    def pop_means(self) -> dict[str, float]:
        means = {k: float(v) / self.counts[k] for k, v in self.sums.items()}
        self.sums.clear()
        self.counts.clear()
        return means


@dataclass
class Progress:
    """The run's counters: saved in every checkpoint, restored on resume."""

    frames: int = 0
    updates: int = 0
    wall_time_s: float = 0.0
    eval_return_mean: float = float("nan")
    eval_return_std: float = float("nan")
    last_eval_frames: int = 0
    last_checkpoint_frames: int = 0
    last_log_frames: int = 0


def default_run_dir(cfg: TrainConfig) -> Path:
    return Path("runs") / f"{cfg.algo.name}-{cfg.env}-{datetime.now():%Y%m%d-%H%M%S}"


def train(cfg: TrainConfig) -> dict:
    """Run (or resume) one training job; returns the summary written to RUN_DIR/summary.json
    (where the file has ``null`` for a figure never measured, the dict has NaN).

    Args:
        cfg: the job, as ``pipeline.config.compose`` builds and validates it; ``cfg.resume`` names
            a run folder to continue (its latest checkpoint that verifies), ``cfg.run_dir`` a new one.

    Raises:
        ConfigError: a setting or run folder that cannot start, before any worker starts.
    """
    info = inspect_env(cfg.env)
    if cfg.collector.backend != "ray":
        _check_startup(cfg.collector.workers, cfg.collector.batch_timeout_s)
    threads = torch.get_num_threads()
    try:
        if cfg.collector.backend != "ray":
            return _train(cfg, info)
        from collectors.ray_workers import ray_runtime

        with ray_runtime(cfg.ray.address, cfg.ray.num_cpus or math.ceil(cfg.collector.workers * cfg.ray.cpus_per_worker)):
            return _train(cfg, info)
    finally:
        torch.set_num_threads(threads)  # the learner's (and TorchRL's) changes end with the run


def _check_startup(workers: int, timeout: float) -> None:
    """Workers that could not all start within ``timeout`` would only time out and restart:
    refused before any starts."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    needed = startup_estimate_s(workers, cores)
    if needed > timeout:
        raise ConfigError(
            f"collector.workers: {workers} workers take about {needed:.0f} s to start on {cores} cores, past "
            f"collector.batch_timeout_s={timeout:g}; use at most {int(timeout * cores / START_CPU_S)} workers "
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
        _check_buffer_fits(resumed.buffer, cfg.replay)
    created = not run_dir.exists()
    with _claim(run_dir):
        if resumed is None and Checkpointer(run_dir / "checkpoints").complete():
            raise ConfigError(
                f"run_dir: {str(run_dir)!r} holds a run already; resume={run_dir} continues it, "
                "or give a new run_dir"
            )
        try:
            summary = _session(cfg, info, run_dir, resumed)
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


def probe_batch(env_id: str, frames: int = 4):
    """A few transitions of random actions, shaped as the workers store them; the run's random
    streams are left as they were."""
    env = make_env(env_id)
    try:
        with torch.random.fork_rng(devices=[]):
            return env.rollout(frames, break_when_any_done=False)
    finally:
        env.close()


def _check_buffer_fits(saved: dict | None, replay) -> None:
    """A resume keeps the buffer's layout: its capacity, the steps its transitions span, and
    whether it holds priorities."""
    if saved is None:  # stopped before its first batch: nothing stored yet
        return
    if saved["capacity"] != replay.capacity:
        raise ConfigError(f"replay.capacity: the run's buffer holds {saved['capacity']} frames at most; resume keeps it "
                          f"(got {replay.capacity})")
    if saved.get("n_step", 1) != replay.n_step:
        raise ConfigError(f"replay.n_step: the run's transitions span {saved.get('n_step', 1)} steps; resume keeps it "
                          f"(got {replay.n_step})")
    if ("priorities" in saved) != replay.prioritized:
        raise ConfigError(f"replay.prioritized: the run's buffer is {'prioritized' if 'priorities' in saved else 'uniform'}; "
                          f"resume keeps it (got {str(replay.prioritized).lower()})")


@contextlib.contextmanager
def _claim(run_dir: Path):
    """The run folder, created and locked for this process: a second training into the same
    folder would share its gate and wipe its buffer, so it stops in one line instead."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        lock = open(run_dir / ".lock", "a")
    except OSError as err:
        raise ConfigError(f"run_dir: cannot write to {str(run_dir)!r} ({err.strerror or err})") from None
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"run_dir: {str(run_dir)!r} is in use by another training") from None
        yield


def _session(cfg: TrainConfig, info: EnvInfo, run_dir: Path, resumed: Checkpoint | None) -> dict:
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
    _seed(cfg.seed)

    learner = make_learner(cfg, make_loss(cfg, info))
    policy = make_worker_policy(cfg, info, learner)
    replay = cfg.replay
    replay_buffer = make_replay_buffer(
        replay.capacity, cfg.algo.batch_size * replay.sample_ahead, run_dir / "buffer",
        lock_timeout=cfg.collector.timeout_s, n_step=replay.n_step,
        priorities=dict(alpha=replay.alpha, beta=replay.beta, eps=replay.eps) if replay.prioritized else None,
    )
    if replay.prioritized:
        check_writes_priority(learner.loss, probe_batch(cfg.env))
    batches = BatchesAhead(replay_buffer, cfg.algo.batch_size, learner.device)

    def sample():
        anneal_beta(replay_buffer, replay.beta, progress.frames / cfg.total_frames)
        return batches()

    def train_on(batch, on_buffer=lambda fn: fn()):
        """One update; with prioritized replay, the batch's slots then take its td_error."""
        meter.add(tuner.run(learner.update, batch))
        if replay.prioritized:
            on_buffer(partial(replay_buffer.update_tensordict_priority, batch))

    checkpointer = Checkpointer(run_dir / "checkpoints")
    progress = Progress()
    lost_on_resume = 0
    if resumed is not None:
        progress = _restore(resumed, learner, replay_buffer, policy)
        if progress.frames >= cfg.total_frames:
            log.warning("the run is at %d frames, total_frames=%d: nothing left to collect (raise total_frames "
                        "to train on)", progress.frames, cfg.total_frames)
        lost_on_resume = _frames_lost(run_dir / "insert_gate", progress.frames)
    limiter = SamplesPerInsert(cfg.utd_ratio, max(cfg.init_random_frames, cfg.algo.batch_size))
    eval_actor = copy.deepcopy(policy.module[0])
    eval_env = make_env(cfg.env)
    eval_env.set_seed(cfg.seed + 10_000)
    logger = TensorboardLogger(exp_name="tb", log_dir=str(run_dir))

    num_workers, fpb = cfg.collector.workers, cfg.collector.frames_per_batch
    tolerance = 2 * num_workers * fpb
    # Workers claim whole batches: a cap that is not a multiple of a batch would admit none at the end.
    frame_cap = math.ceil(cfg.total_frames / fpb) * fpb
    limit = limiter.insert_limit(learner.updates, tolerance, frame_cap)
    gate = InsertGate(run_dir / "insert_gate", fpb, limit=limit, claimed=progress.frames)
    fault_dir = run_dir / "faults"
    shutil.rmtree(fault_dir, ignore_errors=True)
    fault_dir.mkdir()

    threads = cfg.threads or torch.get_num_threads()
    # threads=0 adapts between 1 and the process's count; a compiled or GPU learner keeps its own.
    adaptive = not cfg.threads and not cfg.compile and learner.device.type == "cpu" and threads > 1
    tuner = ThreadTuner([threads, 1] if adaptive else [threads])
    log.info("learner threads: %s", f"measured, 1 to {threads} (threads=N fixes it)" if adaptive else threads)

    def start_workers():
        """TorchRL's collector leaves the learner cores − workers threads when it starts, as if
        the workers were always busy; under the rate limiter they mostly wait (at UTD 1 on 2 cores,
        SAC on HalfCheetah ran 112–126 updates/s on 2 threads against 95–100 on TorchRL's 1)."""
        shape = CollectionShape(
            num_workers, cfg.collector.envs_per_worker, fpb, cfg.collector.sync,
            init_random_frames=max(0, cfg.init_random_frames - progress.frames),
            seed=cfg.seed + progress.frames,
            non_finite=cfg.collector.non_finite,
            nice=cfg.collector.nice,
            share_model=cfg.collector.share_model,
            n_step=replay.n_step,
            gamma=cfg.algo.gamma,
        )
        if cfg.collector.backend == "ray":
            from collectors.ray_workers import RayWorkers

            workers = RayWorkers(
                cfg.env, policy, replay_buffer, gate, shape,
                batch_timeout=cfg.collector.batch_timeout_s, cpus_per_worker=cfg.ray.cpus_per_worker,
            )
        else:
            processes = started(
                partial(make_collector, cfg.env, policy, replay_buffer, shape, fault_dir=fault_dir,
                        timeout=cfg.collector.timeout_s, pre_collect_hook=gate),
                cfg.collector.batch_timeout_s,
            )
            workers = ProcessWorkers(processes, fault_dir, cfg.collector.batch_timeout_s, finished=finished,
                                     write_lock=replay_buffer.write_lock)
        tuner.apply()
        return workers

    inserted_before = replay_buffer.frames_seen - progress.frames

    def all_in() -> bool:
        """Every frame of the run is in the buffer, some perhaps not yet yielded by the collector."""
        return replay_buffer.frames_seen - inserted_before >= cfg.total_frames

    def finished() -> bool:
        """``all_in()``; the workers still waiting at the gate are then let go, to stop."""
        if not all_in():
            return False
        gate.close()
        return True

    written = replay_buffer.write_count
    bar = tqdm(total=cfg.total_frames, initial=progress.frames, disable=not cfg.logger.progress, unit="frame")
    start, start_frames, start_updates = time.monotonic(), progress.frames, learner.updates
    wall_before = progress.wall_time_s
    exit_code, error, restarts, failures = 0, "", 0, []
    push_ms: list[float] = []  # each weight push, publish to every worker's acknowledgment
    lags: list[float] = []  # versions between the learner and the policy that acted, per batch
    rates = {"env_frames_per_s": 0.0, "updates_per_s": 0.0, "updates_per_s_learning": 0.0, "utd_ratio": 0.0}
    learning_start: tuple[float, int] | None = None  # (time, updates) at this session's first update
    # Where this session passes a quarter and three quarters of its frames: the steady rate between
    # them leaves out the start-up, a compilation and the last batches the learner trains alone.
    quarters = [start_frames + (cfg.total_frames - start_frames) * k // 4 for k in (1, 3)]
    marks: list[tuple[float, int, int]] = []  # (time, frames, updates) at each mark
    meter = StatsMeter()
    train_returns: list[float] = []
    with StopSignals() as stop:
        workers = None  # started at the loop's top, and again there after a failure
        try:
            # Updates a stopped run still owed for its last frames come first: the gate would
            # hold the workers back until they are done, and no batch would come to do them.
            for _ in range(limiter.updates_due(progress.frames, learner.updates)):
                with stop.deferred():
                    train_on(sample())
            gate.set_limit(limiter.insert_limit(learner.updates, tolerance, frame_cap))
            while progress.frames < cfg.total_frames and not all_in():
                try:
                    if workers is None:
                        workers = start_workers()
                    for _ in workers.batches():
                        stop.check()
                        new_frames = replay_buffer.frames_seen - inserted_before - progress.frames
                        fresh, written = workers.on_buffer(partial(written_since, replay_buffer, written))
                        if fresh is not None:
                            train_returns += episode_returns(fresh)
                            lags.append(policy_lag(fresh, learner.version))
                        progress.frames += new_frames
                        for _ in range(limiter.updates_due(progress.frames, learner.updates)):
                            if learning_start is None:
                                learning_start = (time.monotonic(), learner.updates)
                            with stop.deferred():
                                batch = workers.on_buffer(sample)
                                train_on(batch, workers.on_buffer)
                                if learner.updates % cfg.publish_every == 0:
                                    pushed = time.perf_counter()
                                    workers.push(learner.publish(policy))
                                    push_ms.append(1000 * (time.perf_counter() - pushed))
                            workers.check()
                        progress.updates = learner.updates
                        # One to two batches per worker ahead. A worker has at most one batch claimed and
                        # not yet inserted; claims beyond that were dropped (TorchRL skips a rollout when a
                        # message arrives mid-collection) and are handed back, so the gate never deadlocks.
                        inserted = replay_buffer.frames_seen - inserted_before
                        lost = max(0, gate.claimed - inserted - num_workers * fpb)
                        gate.set_limit(limiter.insert_limit(learner.updates, tolerance, frame_cap) + lost)
                        if len(marks) < len(quarters) and progress.frames >= quarters[len(marks)]:
                            marks.append((time.monotonic(), progress.frames, learner.updates))
                        elapsed = time.monotonic() - start
                        learning = time.monotonic() - learning_start[0] if learning_start else 0.0
                        rates = {
                            "env_frames_per_s": (progress.frames - start_frames) / elapsed,
                            "updates_per_s": (learner.updates - start_updates) / elapsed,
                            # Since the first update: without the workers' start-up and the random warm-up.
                            "updates_per_s_learning": (learner.updates - learning_start[1]) / learning if learning else 0.0,
                            "utd_ratio": limiter.measured(progress.frames, learner.updates),
                        }
                        if meter.sums and progress.frames - progress.last_log_frames >= cfg.logger.log_every:
                            progress.last_log_frames = progress.frames
                            lag = {"policy_lag": lags[-1] if lags else 0.0, "sample_age": policy_lag(batch, learner.version)}
                            _log_train(logger, progress.frames, meter.pop_means(), rates, lag, len(replay_buffer))
                            logger.log_scalar("train/worker_restarts", restarts, step=progress.frames)
                            if train_returns:
                                logger.log_scalar(
                                    "train/episode_return", sum(train_returns) / len(train_returns), step=progress.frames
                                )
                                train_returns.clear()
                        if progress.frames - progress.last_eval_frames >= cfg.eval_every:
                            _evaluate(cfg, info, learner, eval_actor, eval_env, logger, progress)
                        if progress.frames - progress.last_checkpoint_frames >= cfg.checkpoint_every:
                            progress.wall_time_s = wall_before + time.monotonic() - start
                            workers.on_buffer(
                                partial(_checkpoint, checkpointer, learner, replay_buffer, progress, inserted_before)
                            )
                        bar.update(progress.frames - bar.n)
                        bar.set_postfix(
                            fps=f"{rates['env_frames_per_s']:.0f}",
                            ups=f"{rates['updates_per_s']:.0f}",
                            eval=f"{progress.eval_return_mean:.1f}",
                        )
                        if progress.frames >= cfg.total_frames:
                            break
                except WorkerFailure as failure:
                    if all_in():
                        # Every frame is in, some not yet yielded: sync workers wait for a round
                        # that the gate, at its cap, can no longer give them. The run is done.
                        log.warning("%s, with all %d frames in the buffer: the run ends here", failure, cfg.total_frames)
                        break
                    failures.append({**failure.record(), "frames": progress.frames})
                    trace = failure.fault["traceback"] if failure.fault else ""
                    log.error("%s (run at %d frames)%s", failure, progress.frames, f"\n{trace}" if trace else "")
                    if failure.fatal or restarts == cfg.collector.max_worker_restarts:
                        why = "" if failure.fatal else f" (after {restarts} restarts, collector.max_worker_restarts)"
                        exit_code, error = 1, f"{failure}{why}"
                        break
                    learner.publish(policy)
                    _stop_for_restart(workers, num_workers, replay_buffer, gate, inserted_before, frame_cap)
                    workers = None
                    restarts += 1
                    log.warning("restarting the workers (%d of %d allowed) with policy version %d",
                                restarts, cfg.collector.max_worker_restarts, learner.version)
        except (KeyboardInterrupt, Terminated):
            exit_code = stop.code
        finally:
            stop.armed = False  # from here on a signal is noted: the shutdown and checkpoint finish
            bar.close()
            gate.close()
            if workers is not None:
                workers.shutdown()
        # Batches in flight at the stop were inserted too: the buffer is the truth.
        progress.frames = replay_buffer.frames_seen - inserted_before
        if exit_code == 0 and not stop.code:  # frames the loop never saw yielded still owe updates
            for _ in range(limiter.updates_due(progress.frames, learner.updates)):
                train_on(sample())
            progress.updates = learner.updates
        progress.wall_time_s = wall_before + time.monotonic() - start
        if exit_code == 0 and not stop.code and progress.last_eval_frames != progress.frames:
            stop.armed = True  # the final evaluation may be cut short; the checkpoint after it is not
            try:
                _evaluate(cfg, info, learner, eval_actor, eval_env, logger, progress)
            except (KeyboardInterrupt, Terminated):
                pass
            stop.armed = False
        exit_code = exit_code or stop.code
        try:
            final = _checkpoint(checkpointer, learner, replay_buffer, progress, inserted_before)
        except WriteLockLost:  # a worker stopped mid-write left the lock held; all workers are gone now
            replay_buffer.share(True)
            final = _checkpoint(checkpointer, learner, replay_buffer, progress, inserted_before)
        eval_env.close()
        (run_dir / "insert_gate").unlink()
        summary = {
            "algo": cfg.algo.name,
            "env": cfg.env,
            "loss": cfg.loss or type(learner.loss).__name__,
            "frames": progress.frames,
            "updates": learner.updates,
            "learner_threads": threads,
            "learner_threads_used": {str(count): n for count, n in sorted(tuner.used.items())},
            "wall_time_s": progress.wall_time_s,
            **rates,
            **_steady_rates(marks),
            "eval_return_mean": progress.eval_return_mean,
            "eval_return_std": progress.eval_return_std,
            "policy_version": learner.version,
            "weight_push_ms_median": _quantile(push_ms, 0.5),
            "weight_push_ms_p95": _quantile(push_ms, 0.95),
            "policy_lag_mean": sum(lags) / len(lags) if lags else float("nan"),
            "buffer_size": len(replay_buffer),
            "frames_lost_on_resume": lost_on_resume,
            "worker_restarts": restarts,
            "worker_failures": failures,
            "dropped_non_finite": replay_buffer.dropped.value,
            "exit_code": exit_code,
            "stopped_by": stop.name or None,
            "error": error,
            "run_dir": str(run_dir),
            "checkpoint": str(final),
        }
        (run_dir / "summary.json").write_text(strict_json(summary, indent=2))
        logger.experiment.flush()
        logger.experiment.close()
    return summary


def strict_json(data, **kwargs) -> str:
    """JSON that strict parsers accept: a figure that was never measured (NaN) is ``null``."""
    def finite(value):
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: finite(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [finite(v) for v in value]
        return value

    return json.dumps(finite(data), allow_nan=False, **kwargs)


def _stop_for_restart(workers, num_workers: int, replay_buffer, gate: InsertGate, inserted_before: int,
                      total_frames: int) -> None:
    """Stop what is left of the workers (None: they never started), for fresh ones to start with
    the current weights.

    The buffer's data stay; its write lock is new (a killed worker may hold the old one), and
    the gate forgets the claims of the workers that are gone. Frames a dead worker inserted
    without telling the loop are counted only at the next batch, so the gate lets one batch per
    worker through whatever the ratio: otherwise no batch could ever arrive.
    """
    gate.close()
    if workers is not None:
        workers.kill()
        workers.shutdown(timeout=3.0)
    replay_buffer.share(True)
    frames = replay_buffer.frames_seen - inserted_before
    gate.rebase(frames)
    gate.set_limit(min(frames + num_workers * gate.frames_per_batch, total_frames))


def _quantile(values: list[float], q: float) -> float:
    return float(np.quantile(values, q)) if values else float("nan")


def _frames_lost(gate_file: Path, checkpoint_frames: int) -> int:
    """Frames the killed run collected after its last checkpoint: its gate file outlives it."""
    if not gate_file.exists():  # the run ended cleanly: its final checkpoint holds everything
        return 0
    lost = max(0, InsertGate.read_claimed(gate_file) - checkpoint_frames)
    log.warning("the previous run was killed: about %d frames collected after its last checkpoint are lost", lost)
    return lost


def _seed(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _steady_rates(marks: list[tuple[float, int, int]]) -> dict:
    """Frames and updates per second between the quarter marks (NaN unless the run passed both)."""
    if len(marks) < 2 or marks[1][0] <= marks[0][0]:
        return {"env_frames_per_s_steady": float("nan"), "updates_per_s_steady": float("nan")}
    (t0, f0, u0), (t1, f1, u1) = marks
    return {"env_frames_per_s_steady": (f1 - f0) / (t1 - t0), "updates_per_s_steady": (u1 - u0) / (t1 - t0)}


def _log_train(logger, frames: int, stats: dict, rates: dict, lag: dict, buffer_size: int) -> None:
    for key, value in stats.items():
        logger.log_scalar(f"train/{key}", value, step=frames)
    for key, value in rates.items():
        logger.log_scalar(f"perf/{key}", value, step=frames)
    for key, value in lag.items():
        logger.log_scalar(f"train/{key}", value, step=frames)
    logger.log_scalar("train/buffer_size", buffer_size, step=frames)


def _evaluate(cfg: TrainConfig, info: EnvInfo, learner, eval_actor, eval_env, logger, progress: Progress) -> None:
    learner.load_actor(eval_actor)
    mean, std = evaluate(eval_actor, eval_env, cfg.eval_episodes, info.max_episode_steps or 1000)
    progress.eval_return_mean, progress.eval_return_std = mean, std
    progress.last_eval_frames = progress.frames
    logger.log_scalar("eval/return_mean", mean, step=progress.frames)
    logger.log_scalar("eval/return_std", std, step=progress.frames)


def _checkpoint(checkpointer: Checkpointer, learner, replay_buffer, progress: Progress, inserted_before: int) -> Path:
    """Written under the buffer's write lock: no worker writes while the buffer is copied, so the
    frame counter and the stored frames agree."""
    with replay_buffer.write_lock:
        frames = replay_buffer.frames_seen - inserted_before
        progress.last_checkpoint_frames = frames
        # The loop's own frame count stays: frames inserted since its last batch still owe their
        # updates. The update count is the learner's: a signal may land between two updates.
        saved = {**asdict(progress), "frames": frames, "updates": learner.updates}
        return checkpointer.save(frames, {"learner": learner.state_dict(), "progress": saved}, replay_buffer)


def _restore(checkpoint: Checkpoint, learner, replay_buffer, policy) -> Progress:
    state = checkpoint.state
    learner.load_state_dict(state["learner"])
    restore_buffer(checkpoint, replay_buffer)  # no rows when the run stopped before its first batch
    set_rng_state(state["rng"])
    learner.publish(policy)
    progress = Progress(**state["progress"])
    log.info("resumed from %s at %d frames, %d updates", checkpoint.path, progress.frames, learner.updates)
    return progress
