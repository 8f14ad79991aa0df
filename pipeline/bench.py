"""``offpolicy bench``: the simulator limit, collection, the learner, and end to end, on one machine.

1. ``simulator``: raw gymnasium steps/s of the env in one process, random actions.
2. ``collection``: frames/s into the shared buffer with the real exploration policy, over
   workers × envs_per_worker, sync and async; efficiency = frames/s ÷ (simulator × workers),
   with the simulator limit measured again around each configuration: this machine's speed
   drifts by 2-3× within minutes, so a limit taken once at the start misstates the ratio.
   For k workers, k raw simulators stepping at once give the machine's own ceiling. Beside it,
   TorchRL's ``Collector`` over an env and a policy that cost nothing, in the default shape: the
   least a worker pays a step, and so the most of the raw simulator that shape can write.
3. ``learner``: updates/s through the real ``Learner.update`` (loss, one backward, fused Adam,
   SoftUpdate) on HalfCheetah-sized data (obs 17, act 6), ours against TorchRL's losses, measured
   in interleaved rounds (the median round is reported, so that a noisy machine biases none);
   beside it, each algo's matmul floor: its update's matmuls replayed alone, the rate no
   update on this machine's threads can pass.
4. ``end_to_end``: a real SAC training at UTD 1: frames/s and updates/s, against (3) and against
   the learner alone right after it on the run's threads, with the
   weight-push latency (publish → every worker's acknowledgment) and the policy lag under load,
   and Stable-Baselines3's SAC at one update per step when it is installed (``.[bench]``).
5. ``ray`` (with ``.[ray]``): the same SAC run with ``collector.backend=ray`` beside the process
   backend, and the learner's data cost per update of the two Ray designs: extending its own
   buffer with the batches the actors return, or sampling a Ray-hosted buffer they extend.
6. ``peers``: SAC at UTD 1 by Stable-Baselines3, SBX and TorchRL's sota script, then ours with
   the defaults (pipeline/peers.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import tempfile
import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import torch
import torchrl.objectives as trl
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch.utils._python_dispatch import TorchDispatchMode
from torchrl.data import Bounded
from torchrl.envs import EnvBase
from torchrl.objectives import SoftUpdate

from collectors.envs import EnvError, inspect_env
from collectors.exploration import VERSION_KEY
from collectors.warm import START_METHODS, start_method, worker_pids
from losses import make_deterministic_actor, make_qvalue, make_tanh_normal_actor
from pipeline.arguments import Parser, positive_int
from pipeline.algos import ALGORITHMS, BENCHMARKED
from pipeline.learner import Learner, build_loss
from pipeline.peers import bench_peers, stable_baselines
from pipeline.peers import markdown as peers_markdown
from pipeline.simulator import in_fresh_processes, simulate, simulate_together

OBS_DIM, ACT_DIM = 17, 6


@dataclass
class LearnerResult:
    algo: str
    impl: str
    compiled: bool
    batch_size: int
    device: str
    updates_per_s: float
    rounds: list[float]


def synthetic_batch(batch_size: int, device: torch.device) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(batch_size, OBS_DIM),
            "action": torch.rand(batch_size, ACT_DIM) * 2 - 1,
            ("next", "observation"): torch.randn(batch_size, OBS_DIM),
            ("next", "reward"): torch.randn(batch_size, 1),
            ("next", "done"): torch.zeros(batch_size, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(batch_size, 1, dtype=torch.bool),
        },
        [batch_size],
        device=device,
    )


#: TorchRL's losses, beside ours. "torchrl-sota" is TorchRL's loss stepped as TorchRL's
#: sota-implementations step it (Adam without ``fused``, TorchRL's ``SoftUpdate``); "torchrl" is
#: TorchRL's loss through our learner (fused Adam, foreach soft update), loss against loss.
TORCHRL_LOSSES = {"sac": trl.SACLoss, "td3": trl.TD3Loss, "ddpg": trl.DDPGLoss}


def make_bench_learner(algo: str, impl: str, compiled: bool, device: torch.device, width: int = 256) -> Learner:
    spec = Bounded(-torch.ones(ACT_DIM), torch.ones(ACT_DIM), (ACT_DIM,))
    make_actor = make_tanh_normal_actor if ALGORITHMS[algo].stochastic else make_deterministic_actor
    kwargs = {"gamma": 0.99, "action_spec": spec, "loss_function": "l2"}  # the papers' MSE, on both sides
    if not impl.startswith("torchrl"):
        kwargs.update(ALGORITHMS[algo].paper_settings, **({"policy_delay": 2} if algo == "td3" else {}))
    graphs = impl == "ours-cudagraphs"  # ours, compiled, its kernels replayed as CUDA graphs
    cls = TORCHRL_LOSSES[algo] if impl.startswith("torchrl") else ALGORITHMS[algo].loss_class()
    loss = build_loss(
        cls, make_actor(OBS_DIM, spec, width), make_qvalue(OBS_DIM, ACT_DIM, width),
        **kwargs,
    )
    learner = Learner(loss, lr=3e-4, tau=0.005, device=device, compile=compiled, cuda_graphs=graphs,
                      fused=impl != "torchrl-sota")
    if impl == "torchrl-sota":
        learner.target_updater = SoftUpdate(learner.loss, tau=0.005)
    return learner


def bench_learners(
    configs: list[tuple[str, str, bool]],
    batch_sizes: list[int],
    device: torch.device,
    rounds: int = 5,
    updates_per_round: int = 20,
) -> list[LearnerResult]:
    runs = {}
    for algo, impl, compiled in configs:
        for b in batch_sizes:
            learner = make_bench_learner(algo, impl, compiled, device)
            batch = synthetic_batch(b, device)
            for _ in range(5 if not compiled else 10):  # warm-up (and compilation)
                learner.update(batch)
            runs[algo, impl, compiled, b] = (learner, batch, [])
    # One unmeasured round in the measured order: compiled losses that share TorchRL's forward
    # wrapper still recompiled once there after their own warm-up, and that round ran far slower.
    for learner, batch, _ in runs.values():
        for _ in range(updates_per_round):
            learner.update(batch)
    for _ in range(rounds):
        for learner, batch, times in runs.values():
            _sync(device)
            start = time.perf_counter()
            for _ in range(updates_per_round):
                learner.update(batch)
            _sync(device)
            times.append(updates_per_round / (time.perf_counter() - start))
    return [
        LearnerResult(algo, impl, compiled, b, str(device), statistics.median(times), times)
        for (algo, impl, compiled, b), (_, _, times) in runs.items()
    ]


_MATMULS = {torch.ops.aten.mm.default: 0, torch.ops.aten.addmm.default: 1, torch.ops.aten.bmm.default: 0,
             torch.ops.aten.baddbmm.default: 1}  # op: the index of its first factor


class _RecordMatmuls(TorchDispatchMode):
    """Runs every op; keeps each matmul's op and arguments (tensors as fresh ones of the same
    shape and strides), to replay them alone."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in _MATMULS:
            fresh = [_like(a) if isinstance(a, torch.Tensor) else a for a in args]
            self.calls.append((func, fresh, kwargs or {}))
        return func(*args, **(kwargs or {}))


def _like(tensor: torch.Tensor) -> torch.Tensor:
    """Random values in a tensor of ``tensor``'s shape and strides (an expanded input stays one)."""
    span = 1 + sum((n - 1) * st for n, st in zip(tensor.shape, tensor.stride()) if n > 0)
    base = torch.randn(span, dtype=tensor.dtype, device=tensor.device)
    return base.as_strided(tensor.shape, tensor.stride())


def matmul_floor(algo: str, batch_size: int, device: torch.device, compiled: bool, rounds: int = 5) -> dict:
    """The matmuls of an eager update (forward and backward; TD3's averaged over its actor's
    delay), replayed alone on this machine's threads, in rounds interleaved with our learner's
    updates: no update runs faster than its matmuls, so their rate bounds the learner's, and
    timing the two back to back keeps the machine's drift out of the ratio
    (``docs/performance.md``)."""
    batch = synthetic_batch(batch_size, device)
    learner = make_bench_learner(algo, "ours", False, device)
    for _ in range(2):  # past the first batch's checks
        learner.update(batch)
    cycle = getattr(learner.loss, "policy_delay", 1)  # TD3: the actor's term every policy_delay-th update
    with _RecordMatmuls() as recorder:
        for _ in range(cycle):
            learner.update(batch)
    flops = sum(2 * args[_MATMULS[func]].numel() * args[_MATMULS[func] + 1].shape[-1] for func, args, _ in recorder.calls)

    def replay() -> None:
        for func, args, kwargs in recorder.calls:
            func(*args, **kwargs)

    ours = make_bench_learner(algo, "ours", compiled, device) if compiled else learner

    def updates() -> None:
        for _ in range(cycle):
            ours.update(batch)

    for _ in range(10 if compiled else 3):  # warm-up (and compilation)
        replay()
        updates()
    matmuls, whole = [], []
    for _ in range(rounds):
        for work, times in ((replay, matmuls), (updates, whole)):
            _sync(device)
            start = time.perf_counter()
            for _ in range(10):
                work()
            _sync(device)
            times.append((time.perf_counter() - start) / 10 / cycle)
    seconds = statistics.median(matmuls)
    return {"algo": algo, "batch_size": batch_size, "device": str(device), "compiled": compiled,
            "matmuls": len(recorder.calls) / cycle, "gflop": flops / cycle / 1e9, "matmul_seconds": seconds,
            "gflop_per_s": flops / cycle / seconds / 1e9, "bound_updates_per_s": 1 / seconds,
            "updates_per_s": 1 / statistics.median(whole),
            "fraction_of_bound": statistics.median(m / w for m, w in zip(matmuls, whole))}


def floor_markdown(floors: list[dict]) -> str:
    rows = ["The update's matmuls alone (forward and backward, replayed as bare ops on this machine's threads), "
            "in rounds interleaved with our learner's:", "",
            "| algo | batch | device | matmuls | GFLOP an update | matmul rate, GFLOP/s | bound, updates/s "
            "| ours | compiled | of the bound |", "|---|---|---|---|---|---|---|---|---|---|"]
    rows += [f"| {f['algo']} | {f['batch_size']} | {f['device']} | {f['matmuls']:g} | {f['gflop']:.3f} | "
             f"{f['gflop_per_s']:.1f} | {f['bound_updates_per_s']:.1f} | {f['updates_per_s']:.1f} | {f['compiled']} | "
             f"{f['fraction_of_bound']:.0%} |" for f in floors]
    return "\n".join(rows)


def bench_replay(algo: str, batch_size: int, frames: int = 100_000, rounds: int = 5, updates_per_round: int = 100) -> dict:
    """Learner updates/s drawing its batches from the shared buffer, uniform and prioritized side
    by side (interleaved rounds, one learner): what prioritized replay costs an update.

    Each update samples (a gather of ``replay.sample_ahead`` batches every 8th, from the
    sum-tree when prioritized), trains, and for prioritized replay writes the batch's td errors
    back into the tree; one new frame an update arrives, as at UTD 1, and is marked at the next
    sample.
    """
    from collectors.replay import BatchesAhead, make_replay_buffer

    cpu = torch.device("cpu")
    learner = make_bench_learner(algo, "ours", False, cpu)
    rows = synthetic_batch(frames, cpu)
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind, priorities in (("uniform", None), ("prioritized", {"alpha": 0.6, "beta": 0.4, "eps": 1e-6})):
            replay_buffer = make_replay_buffer(frames + rounds * updates_per_round * 2, batch_size * 8,
                                               Path(tmp) / kind, priorities=priorities)
            replay_buffer.extend(rows)
            runs[kind] = (replay_buffer, BatchesAhead(replay_buffer, batch_size), [])

        def update(replay_buffer, sample) -> None:
            replay_buffer.extend(rows[:1])
            batch = sample()
            learner.update(batch)
            if replay_buffer is runs["prioritized"][0]:
                replay_buffer.update_tensordict_priority(batch)

        for replay_buffer, sample, _ in runs.values():  # warm-up
            for _ in range(20):
                update(replay_buffer, sample)
        for _ in range(rounds):
            for replay_buffer, sample, times in runs.values():
                start = time.perf_counter()
                for _ in range(updates_per_round):
                    update(replay_buffer, sample)
                times.append(updates_per_round / (time.perf_counter() - start))
    uniform, prioritized = (statistics.median(runs[k][2]) for k in ("uniform", "prioritized"))
    return {"algo": algo, "batch_size": batch_size, "buffer_frames": frames, "uniform_updates_per_s": uniform,
            "prioritized_updates_per_s": prioritized, "cost": 1 - prioritized / uniform,
            "rounds": {k: v[2] for k, v in runs.items()}}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def markdown(results: list[LearnerResult]) -> str:
    rows = [
        "| algo | impl | compiled | batch | device | updates/s | vs torchrl eager | vs torchrl-sota |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def ratio(r: LearnerResult, impl: str) -> str:
        ref = [b.updates_per_s for b in results if (b.algo, b.batch_size, b.device, b.impl, b.compiled) == (r.algo, r.batch_size, r.device, impl, False)]
        return f"{r.updates_per_s / ref[0]:.2f}×" if ref else "–"

    for r in results:
        rows.append(
            f"| {r.algo} | {r.impl} | {r.compiled} | {r.batch_size} | {r.device} | {r.updates_per_s:.1f} "
            f"| {ratio(r, 'torchrl')} | {ratio(r, 'torchrl-sota')} |"
        )
    return "\n".join(rows)


@dataclass
class CollectionResult:
    env: str
    workers: int
    envs_per_worker: int
    sync: bool
    frames_per_s: float
    efficiency: float
    simulator_steps_per_s: float
    worker_cpu_share: float
    frames_per_cpu_s: float
    simulator_steps_per_cpu_s: float
    cpu_efficiency: float
    concurrent_simulator_steps_per_s: float
    efficiency_vs_concurrent: float
    frames_per_batch: int


def simulator_limit(env_id: str, seconds: float = 3.0) -> float:
    """Raw ``env.step`` calls per second in this process, resets included."""
    steps, wall, _ = simulate(env_id, seconds)
    return steps / wall


def _cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds the processes have run (Linux ``/proc``), 0 where unreadable."""
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / os.sysconf("SC_CLK_TCK")


def bench_collection(
    env_id: str, workers: int, envs_per_worker: int, sync: bool, seconds: float, frames_per_batch: int | None = None
) -> CollectionResult:
    """Frames/s the workers write into the shared buffer with SAC's exploration policy, the
    learner idle and the rate limiter open; batches of ``frames_per_batch`` frames a worker
    (default: 200 steps of its envs).

    Against the simulator limit measured just before and just after (their mean), by wall
    clock and by CPU time. On a virtual machine the hypervisor may take part of each core when
    all are busy (``top``'s steal), which no code can win back: per CPU second, the ratio says
    what the pipeline's own overhead costs, and ``worker_cpu_share`` how much CPU the workers got.
    """
    from collectors.envs import CollectionShape
    from collectors.factory import make_collector, shutdown_collector
    from collectors.replay import make_replay_buffer
    from pipeline.builder import make_learner, make_loss, make_worker_policy
    from pipeline.config import compose
    from collectors.rate_limiter import InsertGate

    cfg = compose([f"env={env_id}", "device=cpu"])
    info = inspect_env(env_id)
    policy = make_worker_policy(cfg, info, make_learner(cfg, make_loss(cfg, info)))
    fpb = frames_per_batch or 200 * envs_per_worker
    before = simulate(env_id, seconds / 3)
    shape = CollectionShape(workers, envs_per_worker, fpb, sync, init_random_frames=0, seed=0)
    with tempfile.TemporaryDirectory() as tmp, start_method(shape.start_method):
        tmp = Path(tmp)
        replay_buffer = make_replay_buffer(1_000_000, 256, tmp / "buffer")
        (tmp / "faults").mkdir()
        gate = InsertGate(tmp / "gate", fpb, limit=2**62)
        collector = make_collector(env_id, policy, replay_buffer, shape, fault_dir=tmp / "faults", pre_collect_hook=gate)
        try:
            batches = iter(collector)
            for _ in range(2 * workers):  # start-up: spawn, env construction, first rollouts
                next(batches)
            pids = [proc.pid for proc in collector.procs]
            frames, start, cpu = replay_buffer.write_count, time.perf_counter(), _cpu_seconds(pids)
            while time.perf_counter() - start < seconds:
                next(batches)
            wall, cpu = time.perf_counter() - start, _cpu_seconds(pids) - cpu
            frames = replay_buffer.write_count - frames
        finally:
            gate.close()
            shutdown_collector(collector)
    settle()
    after = simulate(env_id, seconds / 3)
    steps, sim_wall, sim_cpu = (x + y for x, y in zip(before, after))
    simulator, simulator_cpu = steps / sim_wall, steps / sim_cpu
    together = simulator if workers == 1 else simulate_together(env_id, workers, seconds / 3)
    rate, per_cpu = frames / wall, frames / cpu if cpu else float("nan")
    return CollectionResult(env_id, workers, envs_per_worker, sync, rate, rate / (simulator * workers), simulator,
                            cpu / (wall * workers), per_cpu, simulator_cpu, per_cpu / simulator_cpu,
                            together, rate / together, fpb)


class _FreeEnv(EnvBase):
    """The real env's specs, and a step that costs only handing back a copy of one of its real
    outputs: under TorchRL's ``Collector``, what is left is the collector's own cost a step."""

    def __init__(self, env_id: str, num_envs: int):
        from collectors.envs import make_env

        real = make_env(env_id, num_envs)
        try:
            super().__init__(batch_size=real.batch_size)
            self.full_observation_spec = real.full_observation_spec.clone()
            self.full_action_spec = real.full_action_spec.clone()
            self.full_reward_spec = real.full_reward_spec.clone()
            self.full_done_spec = real.full_done_spec.clone()
            self._reset_out = real.reset()
            self._step_out = real._step(real.rand_action(self._reset_out.clone()))
        finally:
            real.close()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._step_out.clone()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return self._reset_out.clone()

    def _set_seed(self, seed: int | None) -> None:
        pass


class _FreePolicy(TensorDictModuleBase):
    """A policy that writes a fixed action and version tag, as the workers' policy writes them."""

    def __init__(self, action: torch.Tensor):
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["action", VERSION_KEY]
        self.action, self.version = action, torch.zeros(action.shape[:-1], dtype=torch.int64)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return td.set("action", self.action.clone()).set(VERSION_KEY, self.version.clone())


def collector_floor(env_id: str, envs: int, frames_per_batch: int, seconds: float, track_traj_ids: bool = True) -> float:
    """Microseconds TorchRL's ``Collector`` spends on each step of ``envs`` envs when the env and
    the policy cost nothing: the least a worker built on it pays a step, whatever the simulator.

    In a fresh process on one thread, as a worker runs (in the bench's own process, after the
    other parts, it read nearly twice as high), but without the shared buffer's writes. The
    workers track trajectory ids: TorchRL's ``MultiCollector`` lays out the shared buffer with
    ``("collector", "traj_ids")`` whatever its workers do, and ``SliceSampler`` can slice by them.
    ``track_traj_ids=False`` gives the leanest collector TorchRL offers.
    """
    options = {"track_traj_ids": track_traj_ids}
    return in_fresh_processes(collector_floor_into, (env_id, envs, frames_per_batch, seconds, options),
                              "TorchRL's Collector over a free env")[0]


def collector_floor_into(queue, env_id: str, envs: int, frames_per_batch: int, seconds: float, options: dict) -> None:
    """``collector_floor``'s measurement in the calling process, with ``options`` passed to TorchRL's
    ``Collector`` (``docs/bench/collector_options.py`` times each of its options)."""
    from torchrl.collectors import Collector

    torch.set_num_threads(1)
    env = _FreeEnv(env_id, envs)
    collector = Collector(env, _FreePolicy(env.action_spec.zero()), frames_per_batch=frames_per_batch, total_frames=-1,
                          auto_register_policy_transforms=False, **options)
    try:
        batches = iter(collector)
        for _ in range(3):
            next(batches)
        frames, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            frames += next(batches).numel()
        queue.put(1e6 * (time.perf_counter() - start) * envs / frames)
    finally:
        collector.shutdown()


def policy_forward_us(env_id: str, envs: int, seconds: float) -> tuple[float, float]:
    """Microseconds the workers' SAC policy takes on one step of ``envs`` envs, and its MLP alone
    (the three matmuls and their activations): what a worker pays a step beside the collector.

    In a fresh process on one thread, without gradients and sampling, as a worker runs it."""
    return in_fresh_processes(_policy_forward_into, (env_id, envs, seconds), "the workers' policy")[0]


def _policy_forward_into(queue, env_id: str, envs: int, seconds: float) -> None:
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import MLP

    from collectors.envs import make_env
    from pipeline.builder import make_learner, make_loss, make_worker_policy
    from pipeline.config import compose

    torch.set_num_threads(1)
    cfg, info = compose([f"env={env_id}", "device=cpu"]), inspect_env(env_id)
    policy = make_worker_policy(cfg, info, make_learner(cfg, make_loss(cfg, info)))
    mlp = next(module for module in policy.modules() if isinstance(module, MLP))
    env = make_env(env_id, envs)
    try:
        td = env.reset()
    finally:
        env.close()

    def us_per_call(call) -> float:
        for _ in range(20):
            call()
        calls, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / 2:
            call()
            calls += 1
        return 1e6 * (time.perf_counter() - start) / calls

    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        queue.put((us_per_call(lambda: policy(td)), us_per_call(lambda: mlp(td["observation"]))))


def collection_ceiling(simulator_steps_per_s: float, envs: int, floor_us: float) -> float:
    """The most a worker stepping ``envs`` envs can write, as a share of the raw simulator: its
    envs' own steps, plus the collector's floor a step."""
    simulated_us = 1e6 * envs / simulator_steps_per_s
    return simulated_us / (simulated_us + floor_us)


#: A CPU-bound process that never sleeps: a second experiment or a notebook on the same machine.
BUSY_LOOP = "while True: pass"


def bench_under_load(busy: int, frames: int, overrides: tuple[str, ...] = ()) -> dict:
    """The default job (``offpolicy train`` with only ``total_frames`` and a run folder set),
    run as a user runs it, beside ``busy`` CPU-bound processes; its summary's rates."""
    import subprocess
    import sys

    loops = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(busy)]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run_dir = Path(tmp) / "run"
            subprocess.run([sys.executable, "-m", "pipeline", "train", f"total_frames={frames}", f"run_dir={run_dir}",
                            "logger.progress=false", *overrides], check=True, capture_output=True, timeout=3600)
            summary = json.loads((run_dir / "summary.json").read_text())
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()
    settle()
    keys = ("updates_per_s", "updates_per_s_learning", "updates_per_s_steady", "env_frames_per_s", "learner_threads",
            "learner_threads_used")
    return {"busy": busy, "frames": frames, "overrides": list(overrides), **{k: summary[k] for k in keys}}


def bench_startup(env_id: str, workers: int, start: str) -> dict:
    """One short ``offpolicy train`` from the command, its workers started by ``start``: seconds
    from the command to its first batch in the buffer and to its first update; one worker
    SIGKILLed once the learner trains, and the seconds from its failure being seen to the
    restarted workers' first batch; then from the last update to the process's exit (the final
    evaluation, of one episode, and checkpoint included)."""
    import subprocess
    import sys

    from collectors.rate_limiter import claimed_frames

    batch = 200
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        command = [sys.executable, "-m", "pipeline", "train", f"env={env_id}", f"run_dir={run_dir}",
                   f"collector.workers={workers}", "collector.envs_per_worker=1", f"collector.frames_per_batch={batch}",
                   f"collector.start_method={start}", f"init_random_frames={workers * batch}",
                   f"total_frames={workers * batch * 4}", "utd_ratio=0.25", "compile=false", "eval_every=1000000000", "eval_episodes=1",
                   "logger.progress=false"]
        launched = time.time()
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            while claimed_frames(run_dir / "insert_gate") <= workers * batch * 2 and proc.poll() is None:
                time.sleep(0.01)
            victims = worker_pids(proc.pid)
            if victims:
                os.kill(victims[0], signal.SIGKILL)
            proc.wait(timeout=600)
            exited = time.time()
        finally:
            if proc.poll() is None:
                proc.kill()
        summary = json.loads((run_dir / "summary.json").read_text())
    failure = (summary["worker_failures"] or [{}])[0]
    return {
        "env": env_id, "workers": workers, "start_method": start, "exit_code": summary["exit_code"],
        "first_batch_s": summary["first_batch_at"] - launched,
        "first_update_s": summary["first_update_at"] - launched,
        "restart_s": failure["recovered_at"] - failure["detected_at"] if "recovered_at" in failure else float("nan"),
        "shutdown_s": exited - summary["last_update_at"],
    }


def bench_ready(env_id: str, workers: int, start: str) -> dict:
    """Seconds from the learner asking for ``workers`` workers of 4 envs (the collector's
    constructor) to every one reporting ready, and to the first batch; the fork server already
    running, as it is by then in a run (it starts with the command)."""
    from collectors.envs import CollectionShape
    from collectors.factory import make_collector, shutdown_collector
    from collectors.replay import make_replay_buffer
    from collectors.supervisor import started
    from collectors.warm import wait_ready, warm_up
    from pipeline.builder import make_learner, make_loss, make_worker_policy
    from pipeline.config import compose

    cfg = compose([f"env={env_id}", "device=cpu", "compile=false"])
    info = inspect_env(env_id)
    policy = make_worker_policy(cfg, info, make_learner(cfg, make_loss(cfg, info)))
    with tempfile.TemporaryDirectory() as tmp, start_method(start):
        tmp = Path(tmp)
        replay_buffer = make_replay_buffer(10_000, 256, tmp / "buffer")
        (tmp / "faults").mkdir()
        warm_up(start)
        wait_ready(start)
        shape = CollectionShape(workers, 4, 256, False, init_random_frames=0, seed=0, start_method=start)
        asked = time.perf_counter()
        collector = started(partial(make_collector, env_id, policy, replay_buffer, shape, fault_dir=tmp / "faults"), 900)
        ready = time.perf_counter() - asked
        next(iter(collector))
        first = time.perf_counter() - asked
        shutdown_collector(collector)
    settle()
    return {"env": env_id, "workers": workers, "start_method": start, "ready_s": ready, "first_batch_s": first}


def bench_compile(env_id: str, updates: int = 500) -> dict:
    """Seconds the CPU update's compilation takes with Inductor's cache empty (cold) and after
    that (warm: the same update compiled before, by another process), and ms an update eager and
    compiled; each in a fresh process (dynamo's own caches empty), 1 thread, sampling included."""
    with tempfile.TemporaryDirectory() as cache:
        runs = {mode: in_fresh_processes(_compile_cost_into, (env_id, mode, cache, updates), f"compile ({mode})")[0]
                for mode in ("cold", "warm", "eager")}
    return {"env": env_id, "compile_cold_s": runs["cold"]["compile_s"], "compile_warm_s": runs["warm"]["compile_s"],
            "update_ms_eager": runs["eager"]["update_ms"], "update_ms_compiled": runs["warm"]["update_ms"]}


def _compile_cost_into(queue, env_id: str, mode: str, cache: str, updates: int) -> None:
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache
    from collectors.envs import make_env
    from collectors.replay import make_replay_buffer
    from pipeline.builder import make_learner, make_loss
    from pipeline.config import compose

    cfg = compose([f"env={env_id}", "device=cpu", f"compile={str(mode != 'eager').lower()}"])
    learner = make_learner(cfg, make_loss(cfg, inspect_env(env_id)))
    with tempfile.TemporaryDirectory() as tmp:
        replay_buffer = make_replay_buffer(10_000, cfg.algo.batch_size, Path(tmp) / "buffer")
        env = make_env(env_id, 1)
        replay_buffer.extend(env.rollout(1000, break_when_any_done=False).reshape(-1))
        batches = [replay_buffer.sample() for _ in range(updates + 2)]
        start = time.perf_counter()
        if learner.compile_ahead(batches[0]):
            learner.compiled(None)
        compile_s = time.perf_counter() - start
        torch.set_num_threads(1)
        for batch in batches[:2]:
            learner.update(batch)
        start = time.perf_counter()
        for batch in batches[2:2 + updates]:
            learner.update(batch)
        update_ms = 1000 * (time.perf_counter() - start) / len(batches[2:2 + updates])
    queue.put({"compile_s": compile_s, "update_ms": update_ms})


def bench_checkpoint(env_id: str, frames: int) -> dict:
    """Seconds to write, verify and restore a checkpoint whose buffer holds ``frames`` frames of
    ``env_id`` (a random rollout's frames, repeated), and its size."""
    from collectors.envs import make_env
    from collectors.replay import make_replay_buffer
    from pipeline.checkpoint import Checkpointer, restore_buffer

    env = make_env(env_id)
    rollout = env.rollout(1000, break_when_any_done=False)
    env.close()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        replay_buffer = make_replay_buffer(frames, 256, tmp / "buffer")
        while len(replay_buffer) < frames:
            replay_buffer.extend(rollout[: frames - len(replay_buffer)])
        state = {"learner": {"w": torch.zeros(300_000)}, "progress": {}}  # a 256x256 SAC's size
        checkpointer = Checkpointer(tmp / "checkpoints")
        start = time.perf_counter()
        path = checkpointer.save(frames, state, replay_buffer)
        written = time.perf_counter() - start
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        start = time.perf_counter()
        checkpoint = checkpointer.load_latest()
        verified = time.perf_counter() - start
        restored = make_replay_buffer(frames, 256, tmp / "restored")
        start = time.perf_counter()
        restore_buffer(checkpoint, restored)
        restore = time.perf_counter() - start
    return {"env": env_id, "frames": frames, "bytes": size, "write_s": written, "verify_s": verified,
            "restore_s": restore}


def settle(seconds: float = 2.0) -> None:
    """Wait for exited workers to be reaped, then idle: a learner measured right after a
    collection ran at 82 updates/s, and at 122 after 5 s more (the workers' teardown)."""
    import multiprocessing

    for child in multiprocessing.active_children():
        child.join(timeout=10)
    time.sleep(seconds)


def bench_end_to_end(
    env_id: str, frames: int, learner_rate: float, backend: str = "process", envs_per_worker: int | None = None,
    compile: bool | None = None, workers: int | None = None,
) -> dict:
    """A real SAC run at UTD 1 (warm-up of one batch only), against the learner-only rate, and
    against the learner alone right before and right after it on the run's threads: this
    machine's speed drifts within a minute, and their mean brackets the run.
    ``workers``, ``envs_per_worker``, ``compile``: the config's defaults (the machine's choice,
    pipeline/machine.py) when None; a given ``envs_per_worker`` takes the default
    frames_per_batch rounded up to whole steps. A compiled run is compared with the compiled
    learner alone (its compilation, a few seconds from Inductor's cache, counts in the run). The
    steady rates, over the middle half of the frames, leave out the start-up, the compilation and
    the last batches, which the learner trains with the workers stopped: the learner alone and
    Stable-Baselines3 are timed after their warm-up too."""
    from pipeline.config import CollectorConfig, compose
    from pipeline.training import train

    shape = [f"collector.workers={workers}"] if workers else []
    if envs_per_worker:
        fpb = -(-CollectorConfig().frames_per_batch // envs_per_worker) * envs_per_worker
        shape += [f"collector.envs_per_worker={envs_per_worker}", f"collector.frames_per_batch={fpb}"]
    if compile is not None:
        shape.append(f"compile={str(compile).lower()}")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose([*shape,
            f"env={env_id}", f"total_frames={frames}", "init_random_frames=256", f"eval_every={10 * frames}",
            f"checkpoint_every={10 * frames}", f"run_dir={tmp}/run", "logger.progress=false", "eval_episodes=1",
            f"collector.backend={backend}",
        ])
        settle()
        before = _learner_alone(torch.get_num_threads(), cfg.compile)  # the threads train() takes under threads=0
        summary = train(cfg)
    keys = ("env_frames_per_s", "updates_per_s", "updates_per_s_learning", "env_frames_per_s_steady",
            "updates_per_s_steady", "utd_ratio", "weight_push_ms_median", "weight_push_ms_p95", "policy_lag_mean",
            "learner_threads")
    result = {"env": env_id, "backend": backend, "workers": cfg.collector.workers,
              "envs_per_worker": cfg.collector.envs_per_worker, "frames_per_batch": cfg.collector.frames_per_batch,
              "compiled": cfg.compile, "frames": frames, **{k: summary[k] for k in keys},
              "learner_only_updates_per_s": learner_rate}
    result["fraction_of_learner_only"] = summary["updates_per_s"] / learner_rate
    settle()
    after = _learner_alone(summary["learner_threads"], cfg.compile)
    result["learner_only_before_updates_per_s"] = before
    result["learner_only_same_threads_updates_per_s"] = after
    result["fraction_of_learner_only_same_threads"] = summary["updates_per_s"] / after
    result["fraction_of_learner_only_around"] = summary["updates_per_s"] / ((before + after) / 2)
    result["fraction_of_learner_only_around_steady"] = summary["updates_per_s_steady"] / ((before + after) / 2)
    result["fraction_of_learner_only_learning"] = summary["updates_per_s_learning"] / learner_rate
    return result


#: The end-to-end runs' hand-tuned shape beside the defaults, (workers, envs per worker): one
#: worker stepping a vector env of 64, the fewest wake-ups a frame (docs/performance.md).
BATCHED_SHAPE = (1, 64)
#: Frames of a full run's end-to-end runs: long enough that the start-up (the workers', a
#: compilation) is a small part of the run, so that a whole run's rate is what a long training sees.
E2E_FRAMES = 40_000


def _end_to_end_line(e2e: dict, sb3: float | None, quick: bool) -> str:
    return (
        f"end to end (SAC{', compiled' if e2e['compiled'] else ''}, {e2e['env']}, UTD 1, {e2e['frames']} frames, "
        f"{e2e['workers']} workers × {e2e['envs_per_worker']} env(s)): {e2e['env_frames_per_s']:.1f} frames/s, "
        f"{e2e['updates_per_s']:.1f} updates/s = {100 * e2e['fraction_of_learner_only']:.0f}% of the learner-only "
        f"{e2e['learner_only_updates_per_s']:.1f}, and {100 * e2e['fraction_of_learner_only_around']:.0f}% of the "
        f"learner alone right before and after on the run's {e2e['learner_threads']} thread(s) ({e2e['learner_only_before_updates_per_s']:.1f} and "
        f"{e2e['learner_only_same_threads_updates_per_s']:.1f}); "
        f"since its first update {e2e['updates_per_s_learning']:.1f} updates/s = "
        f"{100 * e2e['fraction_of_learner_only_learning']:.0f}% of the learner-only; over the middle half of its "
        f"frames {e2e['updates_per_s_steady']:.1f} updates/s = {100 * e2e['fraction_of_learner_only_around_steady']:.0f}% "
        f"of the learner alone around it; weight push median "
        f"{e2e['weight_push_ms_median']:.1f} ms, p95 {e2e['weight_push_ms_p95']:.1f} ms; "
        f"policy lag {e2e['policy_lag_mean']:.2f} versions; "
        + (f"Stable-Baselines3 SAC {sb3:.1f} steps/s (before and after the runs: "
           f"{' and '.join(f'{x:.1f}' for x in e2e['sb3_sac_steps_per_s_before_after'])}), ours {e2e['vs_sb3']:.2f}× that "
           f"({e2e['vs_sb3_steady']:.2f}× over the middle half)" if sb3
           else "Stable-Baselines3: full runs only" if quick else "Stable-Baselines3 not installed")
        + (_rounds_line(e2e["rounds"]) if "rounds" in e2e else "")
    )


def _rounds_line(rounds: list[dict]) -> str:
    def each(key: str, form: str) -> str:
        return ", ".join(form.format(r[key]) for r in rounds)

    line = (f"; the median of {len(rounds)} rounds by the steady rate: steady updates/s "
            f"{each('updates_per_s_steady', '{:.1f}')}, steady vs the learner alone around it "
            f"{each('fraction_of_learner_only_around_steady', '{:.0%}')}")
    return line + (f", vs SB3 steady {each('vs_sb3_steady', '{:.2f}×')}" if rounds[0]["vs_sb3_steady"] else "")


def _median_run(runs: list[dict]) -> dict:
    """The run of median steady rate (the lower one of an even count), with every run's record
    under ``rounds`` when there are several."""
    middle = sorted(runs, key=lambda r: r["updates_per_s_steady"])[(len(runs) - 1) // 2]
    return {**middle, "rounds": [dict(r) for r in runs]} if len(runs) > 1 else middle


def _learner_alone(threads: int, compile: bool = False) -> float:
    """SAC's learner alone (B=256, 3 rounds) on ``threads`` intra-op threads."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return bench_learners([("sac", "ours", compile)], [256], _learner_device(), rounds=3)[0].updates_per_s
    finally:
        torch.set_num_threads(previous)


def _learner_device() -> torch.device:
    """Where training's ``device=auto`` puts the learner."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def bench_ray_buffers(env_id: str, batches: int = 20, samples: int = 200) -> dict:
    """Milliseconds of the learner's time per update at UTD 1 (200-frame batches), for the two
    ways Ray actors can feed it: fetch each batch and extend a local buffer, then sample it; or
    sample a Ray-hosted buffer (TorchRL's ``service_backend="ray"``) that the actors extend."""
    import ray
    from torchrl.collectors.distributed import RayCollector
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from collectors.envs import env_factory
    from collectors.replay import make_replay_buffer

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        collector = RayCollector([env_factory(env_id)] * 2, None, collector_class="single", frames_per_batch=200,
                                 total_frames=-1, remote_configs={"num_cpus": 1}, weight_sync_schemes={})
        hosted = ReplayBuffer(storage=partial(LazyTensorStorage, 100_000), batch_size=256, service_backend="ray",
                              service_backend_options={"remote_config": {"num_cpus": 0}})
        with tempfile.TemporaryDirectory() as tmp:
            local = make_replay_buffer(100_000, 256, Path(tmp) / "buffer")
            fetch = []
            for i in range(batches):
                ref = collector.remote_collectors[i % 2].next.remote()
                ray.wait([ref])  # collected: from here on, the learner's time
                start = time.perf_counter()
                batch = ray.get(ref)
                local.extend(batch)
                fetch.append(time.perf_counter() - start)
                hosted.extend(batch)  # what an actor would do, off the learner's time
            local_sample = _median_time(local.sample, samples)
            hosted_sample = _median_time(hosted.sample, samples)
        collector.shutdown()
    finally:
        ray.shutdown()
    local_ms = 1000 * (statistics.median(fetch) / 200 + local_sample)
    return {"local_ms_per_update": local_ms, "hosted_ms_per_update": 1000 * hosted_sample,
            "local_fetch_extend_ms_per_batch": 1000 * statistics.median(fetch), "local_sample_ms": 1000 * local_sample}


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_sb3(env_id: str, steps: int) -> float | None:
    """Stable-Baselines3 SAC updates/s at one update per step (same sizes), timed as the peers
    part times it; None when it is not installed."""
    return stable_baselines("sb3", env_id, steps).get("updates_per_s")


def collection_markdown(simulator: float, results: list[CollectionResult], floor: dict | None = None) -> str:
    rows = [
        f"simulator limit ({results[0].env if results else ''}, one process): {simulator:.0f} steps/s",
        "",
        "| workers | envs/worker | frames/batch | sync | frames/s | simulator steps/s (around it) | efficiency vs simulator × workers "
        "| simulators at once, steps/s | efficiency vs them "
        "| CPU the workers got | frames per worker CPU s | simulator steps per CPU s | efficiency per CPU s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows += [
        f"| {r.workers} | {r.envs_per_worker} | {r.frames_per_batch} | {r.sync} | {r.frames_per_s:.0f} | {r.simulator_steps_per_s:.0f} "
        f"| {100 * r.efficiency:.0f}% | {r.concurrent_simulator_steps_per_s:.0f} | {100 * r.efficiency_vs_concurrent:.0f}% "
        f"| {100 * r.worker_cpu_share:.0f}% | {r.frames_per_cpu_s:.0f} "
        f"| {r.simulator_steps_per_cpu_s:.0f} | {100 * r.cpu_efficiency:.0f}% |"
        for r in results
    ]
    if floor:
        rows += ["", f"TorchRL's Collector alone, {floor['envs_per_worker']} envs in {floor['frames_per_batch']}-frame batches "
                 f"(an env and a policy that cost nothing): {floor['us_per_step']:.0f} µs a step "
                 f"({floor['us_per_step_without_traj_ids']:.0f} µs with `track_traj_ids=False`); beside the simulator's "
                 f"own steps, no worker of the default shape can write more than {100 * floor['ceiling']:.0f}% of the "
                 f"raw simulator ({100 * floor['ceiling_without_traj_ids']:.0f}% without trajectory ids; it writes "
                 f"{100 * floor['default_efficiency']:.0f}%)",
                 "", f"The workers' SAC policy, {floor['envs_per_worker']} envs a step: {floor['policy_us']:.0f} µs (its MLP "
                 f"alone {floor['mlp_us']:.0f} µs); with it beside the leanest collector, no worker can write more than "
                 f"{100 * floor['ceiling_with_policy']:.0f}% ({100 * floor['ceiling_with_mlp']:.0f}% with the bare MLP)"]
    return "\n".join(rows)


def plot(collection: list[CollectionResult], learner: list[LearnerResult], path: Path) -> None:
    """Collection frames/s per configuration and learner updates/s per loss, as bars."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("no plot: matplotlib is missing (pip install -e '.[bench]')")
        return
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    left.bar([f"{r.workers}w×{r.envs_per_worker}e\n{'sync' if r.sync else 'async'}" for r in collection],
             [r.frames_per_s for r in collection])
    left.set_ylabel("frames/s into the buffer")
    left.set_title("collection")
    right.bar([f"{r.algo} {r.impl}\n{'compiled' if r.compiled else 'eager'} B{r.batch_size}" for r in learner],
              [r.updates_per_s for r in learner])
    right.set_ylabel("updates/s")
    right.set_title("learner")
    right.tick_params(axis="x", labelrotation=90, labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


#: What ``--parts`` takes.
PARTS = {"simulator", "collection", "learner", "replay", "end_to_end", "ray", "startup", "compile", "checkpoint", "under-load",
         "peers"}


def _e2e_frames(text: str) -> int:
    """Past the end-to-end runs' 256 frames of warm-up, with a middle half left to time."""
    frames = positive_int(text)
    if frames < 1000:
        raise argparse.ArgumentTypeError(f"must be >= 1000, got {frames}")
    return frames


def _sizes(text: str) -> list[int]:
    return [positive_int(size) for size in text.split(",")]


def _simulator_and_collection(args, parts: set, report: dict, sections: list) -> list[CollectionResult]:
    """The simulator's limit; with the collection part, frames/s of each collection shape against it."""
    collection: list[CollectionResult] = []
    report["simulator_steps_per_s"] = simulator = simulator_limit(args.env, 1.0 if args.quick else 3.0)
    if "collection" in parts:
        from pipeline.config import compose

        default = compose([f"env={args.env}"]).collector  # the shape and batches this machine's defaults choose
        shapes = [(1, 1, False), (1, 64, False), (2, 32, False)]
        if not args.quick:
            shapes += [(2, 1, False), (2, 1, True), (1, 8, False), (2, 8, False), (2, 8, True), (1, 32, False), (2, 64, False),
                       (1, 128, False), (1, 256, False), (2, 128, False), (2, 256, False)]
        grid = [(default.workers, default.envs_per_worker, default.sync, default.frames_per_batch)]
        grid += [(workers, envs, sync, None) for workers, envs, sync in shapes]  # None: 200 steps a batch
        for workers, envs, sync, fpb in dict.fromkeys(grid):
            collection.append(bench_collection(args.env, workers, envs, sync, 2.0 if args.quick else 8.0, fpb))
        report["collection"] = [asdict(r) for r in collection]
        envs, seconds = default.envs_per_worker, 1.0 if args.quick else 3.0
        floor, lean = (collector_floor(args.env, envs, default.frames_per_batch, seconds, track_traj_ids)
                       for track_traj_ids in (True, False))
        policy_us, mlp_us = policy_forward_us(args.env, envs, seconds)
        # The default shape's simulator rate, measured around it.
        ceiling = partial(collection_ceiling, collection[0].simulator_steps_per_s, envs)
        report["collector_floor"] = {
            "envs_per_worker": envs, "frames_per_batch": default.frames_per_batch,
            "us_per_step": floor, "ceiling": ceiling(floor),
            "us_per_step_without_traj_ids": lean, "ceiling_without_traj_ids": ceiling(lean),
            "policy_us": policy_us, "mlp_us": mlp_us,
            "ceiling_with_policy": ceiling(lean + policy_us), "ceiling_with_mlp": ceiling(lean + mlp_us),
            "default_efficiency": collection[0].efficiency,
        }
    sections.append(collection_markdown(simulator, collection, report.get("collector_floor")))
    return collection


def _learners(args, algos: list[str], report: dict, sections: list) -> list[LearnerResult]:
    """Updates/s of our losses and TorchRL's, eager and compiled, on each device."""
    results: list[LearnerResult] = []
    settle()
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    compiled = [False] if args.quick else [False, True]
    impls = ("ours", "torchrl", "torchrl-sota")
    configs = [(a, impl, c) for a in algos for impl in impls for c in compiled if impl != "torchrl-sota" or not c]
    batch_sizes = [256] if args.quick else [256, 1024]
    if args.batch_sizes:
        batch_sizes = args.batch_sizes
    graphs = [] if args.quick else [(a, "ours-cudagraphs", True) for a in algos]
    for device in devices:
        on_device = configs + (graphs if device.type == "cuda" else [])
        results += bench_learners(on_device, batch_sizes, device, rounds=3 if args.quick else 5)
    report["learner"] = [asdict(r) for r in results]
    sections.append(markdown(results))
    report["matmul_floor"] = floors = [matmul_floor(a, b, d, compiled[-1], rounds=3 if args.quick else 5)
                                       for d in devices for a in algos for b in batch_sizes]
    sections.append(floor_markdown(floors))
    return results


def _replay_part(args, algos: list[str], report: dict, sections: list) -> None:
    """Updates/s with uniform and prioritized replay, side by side."""
    settle()
    report["replay"] = replay = [bench_replay(a, b) for a in algos for b in (args.batch_sizes or [256])]
    sections.append("Replay (updates/s from the shared buffer, 100k frames, interleaved rounds):\n\n"
                    "| algo | batch | uniform | prioritized | cost |\n|---|---|---|---|---|\n" + "\n".join(
                        f"| {r['algo']} | {r['batch_size']} | {r['uniform_updates_per_s']:.1f} | "
                        f"{r['prioritized_updates_per_s']:.1f} | {r['cost']:.1%} |" for r in replay))


def _end_to_end_part(args, results: list[LearnerResult], e2e_frames: int, report: dict, sections: list) -> None:
    """Whole runs at UTD 1, in each set-up, beside Stable-Baselines3 (full runs)."""
    from pipeline.config import compose

    def rate(compiled: bool) -> float:
        key = ("sac", "ours", compiled, 256, str(_learner_device()))
        ours = [r for r in results if (r.algo, r.impl, r.compiled, r.batch_size, r.device) == key]
        return ours[0].updates_per_s if ours else float("nan")

    # the defaults, as compose chooses them for a run of this length (pipeline/machine.py)
    default_compile = compose([f"env={args.env}", f"total_frames={e2e_frames}", "init_random_frames=256"]).compile
    setups = {"end_to_end": {"compile": default_compile}}
    if not args.quick:
        workers, envs = BATCHED_SHAPE
        setups["end_to_end_batched"] = {"workers": workers, "envs_per_worker": envs, "compile": False}
        setups["end_to_end_compiled"] = {"workers": workers, "envs_per_worker": envs, "compile": True}
    # Stable-Baselines3 right before the runs and after each round of them (full runs only):
    # their mean brackets the runs, as the learner alone does each run.
    sb3_runs = [] if args.quick else [bench_sb3(args.env, 2000)]
    rounds: dict[str, list[dict]] = {name: [] for name in setups}
    for _ in range(args.repeats):  # interleaved: a drift of the machine's speed hits every set-up
        for name, kwargs in setups.items():
            rounds[name].append(bench_end_to_end(args.env, e2e_frames, rate(kwargs.get("compile", False)), **kwargs))
        if sb3_runs and sb3_runs[0] is not None:
            settle()
            sb3_runs.append(bench_sb3(args.env, 2000))
    if not sb3_runs or sb3_runs[0] is None:  # --quick, or Stable-Baselines3 not installed
        sb3_runs = []
    sb3 = statistics.mean(sb3_runs) if sb3_runs else None
    for name, runs in rounds.items():
        for e2e in runs:
            e2e["sb3_sac_steps_per_s"] = sb3
            e2e["sb3_sac_steps_per_s_before_after"] = sb3_runs or None
            e2e["vs_sb3"] = e2e["env_frames_per_s"] / sb3 if sb3 else None
            e2e["vs_sb3_steady"] = e2e["env_frames_per_s_steady"] / sb3 if sb3 else None
        report[name] = e2e = _median_run(runs)
        sections.append(_end_to_end_line(e2e, sb3, args.quick))


def _ray_part(args, e2e_frames: int, report: dict, sections: list) -> None:
    """The Ray backend's run beside the process backend's, and its buffer costs."""
    rate = report.get("end_to_end", {}).get("learner_only_updates_per_s", float("nan"))
    settle()
    e2e = report.get("end_to_end") or bench_end_to_end(args.env, e2e_frames, rate)  # the process run
    ray_e2e = bench_end_to_end(args.env, e2e_frames, rate, backend="ray")
    report["ray"] = ray = {"process": e2e, "ray": ray_e2e, "buffers": bench_ray_buffers(args.env)}
    b = ray["buffers"]
    sections.append(
        f"Ray backend (SAC, {args.env}, UTD 1, {e2e_frames} frames, local Ray with 2 CPUs): "
        f"{ray_e2e['env_frames_per_s']:.1f} frames/s against {e2e['env_frames_per_s']:.1f} with processes "
        f"({ray_e2e['env_frames_per_s'] / e2e['env_frames_per_s']:.2f}×); policy lag {ray_e2e['policy_lag_mean']:.2f} "
        f"versions. Learner's data cost per update: local buffer {b['local_ms_per_update']:.2f} ms "
        f"(fetch + extend {b['local_fetch_extend_ms_per_batch']:.1f} ms per batch, sample {b['local_sample_ms']:.2f} ms), "
        f"Ray-hosted buffer {b['hosted_ms_per_update']:.2f} ms"
    )


def _under_load_part(args, report: dict, sections: list) -> None:
    """The default job alone and beside busy processes."""
    alone = bench_under_load(0, args.under_load_frames)
    loaded = [bench_under_load(n, args.under_load_frames) for n in args.busy]
    report["under_load"] = [alone, *loaded]
    sections.append(f"Under load (the default job, {args.under_load_frames} frames; steady updates/s): alone "
                    f"{alone['updates_per_s_steady']:.1f}; " + "; ".join(
                        f"beside {r['busy']} busy {'process' if r['busy'] == 1 else 'processes'} "
                        f"{r['updates_per_s_steady']:.1f} ({r['updates_per_s_steady'] / alone['updates_per_s_steady']:.0%})"
                        for r in loaded))


def _peers_part(args, report: dict, sections: list) -> None:
    """Stable-Baselines3, SBX, TorchRL's sota script and ours, one after the other, in rounds."""
    report["peers"] = peers = bench_peers(args.env, args.peer_steps, args.peer_frames, args.sota_sac, args.peer_rounds)
    sections.append(peers_markdown(peers))


def _startup_part(args, report: dict, sections: list) -> None:
    """For 1 to 8 workers and each start method: a collector's readiness in the learner, then a
    short run's start-up, restart and shutdown from the command."""
    ready = [bench_ready(args.env, workers, start) for workers in (1, 2, 4, 8) for start in START_METHODS]
    runs = [bench_startup(args.env, workers, start) for workers in (1, 2, 4, 8) for start in START_METHODS]
    report["startup"] = {"ready": ready, "runs": runs}
    rows = [f"| {r['start_method']} | {r['workers']} | {q['ready_s']:.2f} | {r['first_batch_s']:.1f} | "
            f"{r['first_update_s']:.1f} | {r['restart_s']:.1f} | {r['shutdown_s']:.2f} |" for q, r in zip(ready, runs)]
    sections.append(f"Start-up ({args.env}, {os.cpu_count()} cores), seconds: the learner asking for the workers (4 "
                    "envs each) to all of them ready; from the command to the first batch in the buffer and to the "
                    "first update; a SIGKILLed worker's restart (its failure seen to the restarted workers' first "
                    "batch); the last update to the process's exit (a final evaluation of one episode and the "
                    "checkpoint included)\n\n"
                    "| start method | workers | ready | first batch | first update | restart | shutdown |\n"
                    "|---|---|---|---|---|---|---|\n" + "\n".join(rows))


def _compile_part(args, report: dict, sections: list) -> None:
    """The CPU update's compilation, cold and warm, and what it saves an update."""
    report["compile"] = c = bench_compile(args.env)
    saved = c["update_ms_eager"] - c["update_ms_compiled"]
    payback = (f"paid back twice after {2 * c['compile_cold_s'] / saved * 1000:,.0f} updates cold, "
               f"{2 * c['compile_warm_s'] / saved * 1000:,.0f} warm" if saved > 0 else "never paid back")
    sections.append(f"Compilation (SAC on {args.env}, B=256, 256 × 256, 1 thread): {c['compile_cold_s']:.1f} s with "
                    f"Inductor's cache empty, {c['compile_warm_s']:.1f} s with the same update compiled before; "
                    f"{c['update_ms_eager']:.2f} ms an update eager, {c['update_ms_compiled']:.2f} compiled "
                    f"({saved:.2f} ms saved: {payback})")


def _checkpoint_part(args, report: dict, sections: list) -> None:
    """A checkpoint's write, verification and restore times."""
    report["checkpoint"] = c = bench_checkpoint(args.env, args.checkpoint_frames)
    sections.append(f"Checkpoint of {c['frames']:,} {args.env} frames ({c['bytes'] / 2**20:.0f} MiB): written and "
                    f"hashed in {c['write_s']:.2f} s, verified (sha256 of every file) in {c['verify_s']:.2f} s, "
                    f"buffer restored in {c['restore_s']:.2f} s")


def main(argv: list[str]) -> int:
    parser = Parser(prog="offpolicy bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="eager only, batch 256, fewer rounds")
    parser.add_argument("--json", help="write the results to this JSON file")
    parser.add_argument("--algos", default="sac,td3,ddpg")
    parser.add_argument("--batch-sizes", type=_sizes, default=None, help="comma-separated (default 256,1024; --quick 256)")
    parser.add_argument("--threads", type=positive_int, default=None, help="torch intra-op threads")
    parser.add_argument("--env", default="HalfCheetah-v5", help="env of the simulator, collection and end-to-end parts")
    parser.add_argument("--parts", default="simulator,collection,learner,end_to_end",
                        help="comma-separated; also replay (updates/s with uniform and prioritized replay), "
                             "peers (SB3, SBX, TorchRL's sota SAC and ours with the defaults), "
                             "under-load (the default job alone and beside busy processes), "
                             "ray (the Ray backend, needs .[ray]), startup (a run's "
                             "start-up, a worker's restart and the shutdown, per start method), compile (the CPU update's "
                             "compilation, cold and warm, and what it saves), checkpoint (a checkpoint's write, verify and restore time)")
    parser.add_argument("--checkpoint-frames", type=positive_int, default=1_000_000,
                        help="frames in the checkpoint part's buffer")
    parser.add_argument("--busy", type=_sizes, default=[1, 3],
                        help="the under-load part: how many busy processes beside the default job, each count a run")
    parser.add_argument("--under-load-frames", type=positive_int, default=12_000,
                        help="frames of each run of the under-load part (the default job's)")
    parser.add_argument("--repeats", type=positive_int, default=1,
                        help="rounds of the end-to-end runs, interleaved; each set-up reports its run of median steady rate")
    parser.add_argument("--e2e-frames", type=_e2e_frames, default=None,
                        help=f"frames of each end-to-end run (default {E2E_FRAMES:,}; --quick 1,000): a longer run "
                             "pays its start-up over more frames")
    parser.add_argument("--peer-steps", type=positive_int, default=2000,
                        help="the peers part: updates each peer is timed over (TorchRL's script: the difference of its two runs)")
    parser.add_argument("--peer-rounds", type=positive_int, default=1,
                        help="the peers part: rounds of every peer and ours; each ratio is the median of the rounds' own")
    parser.add_argument("--peer-frames", type=positive_int, default=24_000,
                        help="the peers part: frames of our run with the defaults (its steady rate is between the quarter marks)")
    parser.add_argument("--sota-sac", default=None,
                        help="the peers part: a folder with TorchRL's sota-implementations/sac (sac.py, utils.py, config.yaml)")
    parser.add_argument("--md", help="write the tables to this Markdown file")
    parser.add_argument("--plot", help="write the bar charts to this PNG file")
    args = parser.parse_args(argv)
    e2e_frames = args.e2e_frames if args.e2e_frames is not None else 1000 if args.quick else E2E_FRAMES
    parts = set(args.parts.split(","))
    if parts - PARTS:
        parser.error(f"--parts: unknown part {sorted(parts - PARTS)[0]!r}; accepted: {', '.join(sorted(PARTS))}")
    algos = args.algos.split(",")
    unknown = [a for a in algos if a not in BENCHMARKED]
    if unknown:
        parser.error(f"--algos: unknown algo {unknown[0]!r}; accepted: {', '.join(BENCHMARKED)}")
    for flag, path in (("--json", args.json), ("--md", args.md), ("--plot", args.plot)):
        folder = Path(path).resolve().parent if path else None
        if folder is not None and not (folder.is_dir() and os.access(folder, os.W_OK)):
            parser.error(f"{flag}: {str(folder)!r} is not a folder this process can write to")  # before minutes of bench
    if "peers" in parts and args.sota_sac and not (Path(args.sota_sac) / "sac.py").is_file():
        parser.error(f"--sota-sac: {args.sota_sac!r} has no sac.py (a copy of pytorch/rl's sota-implementations/sac)")
    if parts - {"learner", "replay"}:  # every other part steps the env
        try:
            inspect_env(args.env)
        except EnvError as err:
            parser.error(str(err))
    if args.threads:
        torch.set_num_threads(args.threads)
    report: dict = {"machine": platform.platform(), "cpu_threads": torch.get_num_threads(), "torch": torch.__version__}
    sections = [f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}"]
    collection = _simulator_and_collection(args, parts, report, sections) if parts & {"simulator", "collection"} else []
    results = _learners(args, algos, report, sections) if parts & {"learner", "end_to_end"} else []
    if "replay" in parts:
        _replay_part(args, algos, report, sections)
    if "end_to_end" in parts:
        _end_to_end_part(args, results, e2e_frames, report, sections)
    if "ray" in parts:
        _ray_part(args, e2e_frames, report, sections)
    if "under-load" in parts:
        _under_load_part(args, report, sections)
    if "peers" in parts:
        _peers_part(args, report, sections)
    if "startup" in parts:
        _startup_part(args, report, sections)
    if "compile" in parts:
        _compile_part(args, report, sections)
    if "checkpoint" in parts:
        _checkpoint_part(args, report, sections)
    text = "\n\n".join(sections)
    print(text)
    if args.md:
        Path(args.md).write_text(text + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    if args.plot:
        plot(collection, results, Path(args.plot))
    return 0
