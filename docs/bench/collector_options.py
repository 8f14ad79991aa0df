"""TorchRL's Collector over a free env and a free policy (the bench's collector floor), HalfCheetah-v5,
4 envs in 256-frame batches, under each of its options that could make a step cheaper; each in a
fresh process on one thread, two interleaved rounds. Run from the repository root:
``python docs/bench/collector_options.py``."""

import time

import torch

from pipeline.bench import _FreeEnv, _FreePolicy
from pipeline.simulator import in_fresh_processes

OPTIONS = {
    "as the workers run it": {},
    "trust_policy=True": {"trust_policy": True},
    "track_traj_ids=False": {"track_traj_ids": False},
    "return_same_td=True": {"return_same_td": True},
    "use_buffers=False": {"use_buffers": False},
    "all three of trust_policy, track_traj_ids, return_same_td": {
        "trust_policy": True, "track_traj_ids": False, "return_same_td": True},
}


def floor_into(queue, options: dict, seconds: float = 4.0) -> None:
    from torchrl.collectors import Collector

    torch.set_num_threads(1)
    env = _FreeEnv("HalfCheetah-v5", 4)
    collector = Collector(env, _FreePolicy(env.action_spec.zero()), frames_per_batch=256, total_frames=-1,
                          auto_register_policy_transforms=False, **options)
    try:
        batches = iter(collector)
        for _ in range(3):
            next(batches)
        frames, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            frames += next(batches).numel()
        queue.put(1e6 * (time.perf_counter() - start) * 4 / frames)
    finally:
        collector.shutdown()


if __name__ == "__main__":
    for round_ in (1, 2):
        for name, options in OPTIONS.items():
            us = in_fresh_processes(floor_into, (options,), f"the collector with {name}")[0]
            print(f"round {round_}: {name}: {us:.0f} µs a step", flush=True)
