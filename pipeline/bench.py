"""``offpolicy bench``: learner updates/s of our losses against TorchRL's, side by side.

Each configuration runs through the real ``Learner.update`` (loss, one backward, fused Adam,
SoftUpdate) on HalfCheetah-sized data (obs 17, act 6). Configurations are measured in
interleaved rounds and the median round is reported, so that a noisy machine biases none.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from dataclasses import asdict, dataclass

import torch
import torchrl.objectives as trl
from tensordict import TensorDict
from torchrl.data import Bounded

from losses import DDPGLoss, SACLoss, TD3Loss, make_deterministic_actor, make_qvalue, make_tanh_normal_actor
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


#: "torchrl-sota" is TorchRL's loss stepped as TorchRL's sota-implementations step it (Adam
#: without ``fused``); "torchrl" is TorchRL's loss through our learner (fused Adam), loss against loss.
LOSSES = {
    ("sac", "ours"): SACLoss,
    ("sac", "torchrl"): trl.SACLoss,
    ("td3", "ours"): TD3Loss,
    ("td3", "torchrl"): trl.TD3Loss,
    ("ddpg", "ours"): DDPGLoss,
    ("ddpg", "torchrl"): trl.DDPGLoss,
    ("sac", "torchrl-sota"): trl.SACLoss,
    ("td3", "torchrl-sota"): trl.TD3Loss,
    ("ddpg", "torchrl-sota"): trl.DDPGLoss,
}


def make_bench_learner(algo: str, impl: str, compiled: bool, device: torch.device, width: int = 256) -> Learner:
    spec = Bounded(-torch.ones(ACT_DIM), torch.ones(ACT_DIM), (ACT_DIM,))
    make_actor = make_tanh_normal_actor if algo == "sac" else make_deterministic_actor
    kwargs = {"gamma": 0.99, "action_spec": spec}
    if impl.startswith("torchrl"):
        kwargs["loss_function"] = "l2"  # the papers' MSE, as ours
    loss = build_loss(
        LOSSES[algo, impl], make_actor(OBS_DIM, spec, width), make_qvalue(OBS_DIM, ACT_DIM, width), **kwargs
    )
    return Learner(loss, lr=3e-4, tau=0.005, device=device, compile=compiled, fused=impl != "torchrl-sota")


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


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="offpolicy bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="eager only, batch 256, fewer rounds")
    parser.add_argument("--json", help="write the results to this JSON file")
    parser.add_argument("--algos", default="sac,td3,ddpg")
    parser.add_argument("--batch-sizes", default=None, help="comma-separated (default 256,1024; --quick 256)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    compiled = [False] if args.quick else [False, True]
    impls = ("ours", "torchrl", "torchrl-sota")
    configs = [(a, impl, c) for a in args.algos.split(",") for impl in impls for c in compiled if impl != "torchrl-sota" or not c]
    batch_sizes = [256] if args.quick else [256, 1024]
    if args.batch_sizes:
        batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
    results = []
    for device in devices:
        results += bench_learners(configs, batch_sizes, device, rounds=3 if args.quick else 5)
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print(markdown(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": platform.platform(), "learner": [asdict(r) for r in results]}, f, indent=2)
    return 0
