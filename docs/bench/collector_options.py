"""TorchRL's Collector over a free env and a free policy (the bench's collector floor), HalfCheetah-v5,
4 envs in 256-frame batches, under each of its options that could make a step cheaper; each in a
fresh process on one thread, two interleaved rounds. Run from the repository root:
``python docs/bench/collector_options.py``."""

from pipeline.bench import collector_floor_into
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


if __name__ == "__main__":
    for round_ in (1, 2):
        for name, options in OPTIONS.items():
            us = in_fresh_processes(collector_floor_into, ("HalfCheetah-v5", 4, 256, 4.0, options),
                                    f"the collector with {name}")[0]
            print(f"round {round_}: {name}: {us:.0f} µs a step", flush=True)
