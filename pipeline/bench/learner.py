"""``offpolicy bench --parts learner``: updates/s through the real ``Learner.update`` (loss, one
backward, fused Adam, SoftUpdate) on HalfCheetah-sized data (obs 17, act 6), offpolicy against
TorchRL's losses, in interleaved rounds (the median round is reported, so that a noisy machine
biases none); beside it, each algo's matmul floor: its update's matmuls replayed alone, the rate
no update on this machine's threads can pass.
"""

from __future__ import annotations

import dataclasses
import statistics
from dataclasses import asdict, dataclass
from functools import partial

import torch
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode
from torchrl.data import Bounded
from torchrl.objectives import LossModule, SoftUpdate

from collectors.envs import EnvInfo
from pipeline.algos import ALGORITHMS
from pipeline.bench.measure import Report, interleaved_rounds, settle
from pipeline.learner import Learner, build_loss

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


def _bench_loss(algo: str, impl: str, width: int) -> LossModule:
    """``algo``'s loss on HalfCheetah's sizes with its default settings, offpolicy or TorchRL's
    (``impl``) over the same networks, both with the papers' squared error."""
    # "torchrl-sota" is TorchRL's loss stepped as TorchRL's sota-implementations step it (Adam
    # without ``fused``, TorchRL's ``SoftUpdate``); "torchrl" is TorchRL's loss through our
    # learner (fused Adam, foreach soft update), loss against loss.
    algorithm = ALGORITHMS[algo]
    a = dataclasses.replace(algorithm.node(), width=width, loss_function="l2")
    spec = Bounded(-torch.ones(ACT_DIM), torch.ones(ACT_DIM), (ACT_DIM,))
    actor, qvalue, value = algorithm.networks(a, EnvInfo("HalfCheetah-v5", OBS_DIM, spec, 1000))
    torchrl = impl.startswith("torchrl")
    kwargs = {"action_spec": spec, **algorithm.loss_kwargs(a), **({} if torchrl else algorithm.paper_settings)}
    return build_loss(algorithm.loss_class(torchrl), actor, qvalue, value, **kwargs)


def make_bench_learner(algo: str, impl: str, compiled: bool, device: torch.device, width: int = 256) -> Learner:
    graphs = impl == "offpolicy-cudagraphs"  # offpolicy, compiled, its kernels replayed as CUDA graphs
    learner = Learner(_bench_loss(algo, impl, width), lr=3e-4, tau=0.005, device=device, compile=compiled,
                      cuda_graphs=graphs, fused=impl != "torchrl-sota")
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
    updates = {}
    for algo, impl, compiled in configs:
        for b in batch_sizes:
            learner = make_bench_learner(algo, impl, compiled, device)
            batch = synthetic_batch(b, device)
            for _ in range(5 if not compiled else 10):  # warm-up (and compilation)
                learner.update(batch)
            updates[algo, impl, compiled, b] = partial(learner.update, batch)
    # One unmeasured round in the measured order: compiled losses that share TorchRL's forward
    # wrapper still recompiled once there after their own warm-up, and that round ran far slower.
    interleaved_rounds(updates, 1, updates_per_round, device)
    seconds = interleaved_rounds(updates, rounds, updates_per_round, device)
    results = []
    for (algo, impl, compiled, b), each in seconds.items():
        rates = [1 / s for s in each]
        results.append(LearnerResult(algo, impl, compiled, b, str(device), statistics.median(rates), rates))
    return results


def learner_alone(threads: int, compile: bool = False) -> float:
    """SAC's learner alone (B=256, 3 rounds) on ``threads`` intra-op threads."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return bench_learners([("sac", "offpolicy", compile)], [256], learner_device(), rounds=3)[0].updates_per_s
    finally:
        torch.set_num_threads(previous)


def learner_device() -> torch.device:
    """Where training's ``device=auto`` puts the learner."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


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
    learner = make_bench_learner(algo, "offpolicy", False, device)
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

    offpolicy = make_bench_learner(algo, "offpolicy", compiled, device) if compiled else learner

    def updates() -> None:
        for _ in range(cycle):
            offpolicy.update(batch)

    for _ in range(10 if compiled else 3):  # warm-up (and compilation)
        replay()
        updates()
    each = interleaved_rounds({"matmuls": replay, "whole": updates}, rounds, 10, device)
    matmuls, whole = ([s / cycle for s in each[key]] for key in ("matmuls", "whole"))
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
            "| offpolicy | compiled | of the bound |", "|---|---|---|---|---|---|---|---|---|---|"]
    rows += [f"| {f['algo']} | {f['batch_size']} | {f['device']} | {f['matmuls']:g} | {f['gflop']:.3f} | "
             f"{f['gflop_per_s']:.1f} | {f['bound_updates_per_s']:.1f} | {f['updates_per_s']:.1f} | {f['compiled']} | "
             f"{f['fraction_of_bound']:.0%} |" for f in floors]
    return "\n".join(rows)


def learner_markdown(results: list[LearnerResult]) -> str:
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


def part(args, report: Report) -> None:
    """Updates/s of our losses and TorchRL's, eager and compiled, on each device; then the
    matmul floor of each algo and batch size."""
    results: list[LearnerResult] = []
    settle()
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    compiled = [False] if args.quick else [False, True]
    impls = ("offpolicy", "torchrl", "torchrl-sota")
    configs = [(a, impl, c) for a in args.algos for impl in impls for c in compiled if impl != "torchrl-sota" or not c]
    batch_sizes = [256] if args.quick else [256, 1024]
    if args.batch_sizes:
        batch_sizes = args.batch_sizes
    graphs = [] if args.quick else [(a, "offpolicy-cudagraphs", True) for a in args.algos]
    for device in devices:
        on_device = configs + (graphs if device.type == "cuda" else [])
        results += bench_learners(on_device, batch_sizes, device, rounds=3 if args.quick else 5)
    report.add(learner_markdown(results), learner=[asdict(r) for r in results])
    floors = [matmul_floor(a, b, d, compiled[-1], rounds=3 if args.quick else 5)
              for d in devices for a in args.algos for b in batch_sizes]
    report.add(floor_markdown(floors), matmul_floor=floors)
