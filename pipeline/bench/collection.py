"""``offpolicy bench --parts simulator,collection``: frames/s into the shared buffer with the
real exploration policy, over workers × envs_per_worker, sync and async, against the simulator.

Efficiency = frames/s ÷ (simulator × workers), with the simulator limit measured again around
each configuration: this machine's speed drifts by 2-3× within minutes, so a limit taken once
at the start misstates the ratio. For k workers, k raw simulators stepping at once give the
machine's own ceiling. Beside it, TorchRL's ``Collector`` over an env and a policy that cost
nothing, in the default shape: the least a worker pays a step, and so the most of the raw
simulator that shape can write. ``--parts collector-options`` times that floor under each of
TorchRL's options that could make a step cheaper.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from collectors.envs import inspect_env
from collectors.exploration import VERSION_KEY
from collectors.warm import start_method
from pipeline.bench.measure import Report, settle
from pipeline.bench.simulator import (
    in_fresh_processes,
    simulate,
    simulate_together,
    simulator_limit,
)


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
    from collectors.processes import make_collector, shutdown_collector
    from collectors.rate_limiter import InsertGate
    from collectors.replay import make_replay_buffer
    from pipeline.builder import make_learner, make_loss, make_worker_policy
    from pipeline.config import compose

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


def collector_floor(env_id: str, envs: int, frames_per_batch: int, seconds: float, **options) -> float:
    """Microseconds TorchRL's ``Collector`` spends on each step of ``envs`` envs when the env and
    the policy cost nothing: the least a worker built on it pays a step, whatever the simulator.

    In a fresh process on one thread, as a worker runs (in the bench's own process, after the
    other parts, it read nearly twice as high), but without the shared buffer's writes.
    ``options`` go to the ``Collector``. The workers track trajectory ids (its default):
    TorchRL's ``MultiCollector`` lays out the shared buffer with ``("collector", "traj_ids")``
    whatever its workers do, and ``SliceSampler`` can slice by them. ``track_traj_ids=False``
    gives the leanest collector TorchRL offers.
    """
    what = "TorchRL's Collector over a free env" + "".join(f", {k}={v}" for k, v in options.items())
    return in_fresh_processes(_collector_floor_into, (env_id, envs, frames_per_batch, seconds, options), what)[0]


def _collector_floor_into(queue, env_id: str, envs: int, frames_per_batch: int, seconds: float, options: dict) -> None:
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


def part(args, report: Report, collection_too: bool) -> None:
    """The simulator's limit; with ``collection_too``, frames/s of each collection shape against
    it, and the collector's floor in the default shape."""
    collection: list[CollectionResult] = []
    simulator = simulator_limit(args.env, 1.0 if args.quick else 3.0)
    records: dict = {"simulator_steps_per_s": simulator}
    if collection_too:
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
        records["collection"] = [asdict(r) for r in collection]
        envs, seconds = default.envs_per_worker, 1.0 if args.quick else 3.0
        floor, lean = (collector_floor(args.env, envs, default.frames_per_batch, seconds, track_traj_ids=track_traj_ids)
                       for track_traj_ids in (True, False))
        policy_us, mlp_us = policy_forward_us(args.env, envs, seconds)
        # The default shape's simulator rate, measured around it.
        ceiling = partial(collection_ceiling, collection[0].simulator_steps_per_s, envs)
        records["collector_floor"] = {
            "envs_per_worker": envs, "frames_per_batch": default.frames_per_batch,
            "us_per_step": floor, "ceiling": ceiling(floor),
            "us_per_step_without_traj_ids": lean, "ceiling_without_traj_ids": ceiling(lean),
            "policy_us": policy_us, "mlp_us": mlp_us,
            "ceiling_with_policy": ceiling(lean + policy_us), "ceiling_with_mlp": ceiling(lean + mlp_us),
            "default_efficiency": collection[0].efficiency,
        }
    report.add(collection_markdown(simulator, collection, records.get("collector_floor")), **records)


#: TorchRL's ``Collector`` options that could make a step cheaper, alone and together.
COLLECTOR_OPTIONS = {
    "as the workers run it": {},
    "trust_policy=True": {"trust_policy": True},
    "track_traj_ids=False": {"track_traj_ids": False},
    "return_same_td=True": {"return_same_td": True},
    "use_buffers=False": {"use_buffers": False},
    "all three of trust_policy, track_traj_ids, return_same_td": {
        "trust_policy": True, "track_traj_ids": False, "return_same_td": True},
}


def options_part(args, report: Report) -> None:
    """The collector's floor (4 envs in 256-frame batches) under each of ``COLLECTOR_OPTIONS``, in
    two interleaved rounds: which option, if any, makes a worker's step cheaper."""
    seconds = 1.0 if args.quick else 4.0
    rounds = [{name: collector_floor(args.env, 4, 256, seconds, **options) for name, options in COLLECTOR_OPTIONS.items()}
              for _ in range(2)]
    rows = [f"| {name} | {rounds[0][name]:.0f} | {rounds[1][name]:.0f} |" for name in COLLECTOR_OPTIONS]
    report.add(f"TorchRL's Collector alone ({args.env}, 4 envs in 256-frame batches, an env and a policy that cost "
               "nothing), µs a step under each of its options, two interleaved rounds:\n\n"
               "| option | round 1 | round 2 |\n|---|---|---|\n" + "\n".join(rows),
               collector_options={name: [r[name] for r in rounds] for name in COLLECTOR_OPTIONS})
