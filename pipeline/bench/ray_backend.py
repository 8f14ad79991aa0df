"""``offpolicy bench --parts ray`` (with ``.[ray]``): the SAC run with ``collector.backend=ray``
beside the process backend, and the learner's data cost per update of the two Ray designs:
extending its own buffer with the batches the actors return, or sampling a Ray-hosted buffer
they extend.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from functools import partial
from pathlib import Path

from pipeline.bench.e2e import bench_end_to_end
from pipeline.bench.measure import Report, median_seconds, settle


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
            local_sample = median_seconds(local.sample, samples)
            hosted_sample = median_seconds(hosted.sample, samples)
        collector.shutdown()
    finally:
        ray.shutdown()
    local_ms = 1000 * (statistics.median(fetch) / 200 + local_sample)
    return {"local_ms_per_update": local_ms, "hosted_ms_per_update": 1000 * hosted_sample,
            "local_fetch_extend_ms_per_batch": 1000 * statistics.median(fetch), "local_sample_ms": 1000 * local_sample}


def part(args, report: Report) -> None:
    """The Ray backend's run beside the process backend's, and its buffer costs."""
    rate = report.records.get("end_to_end", {}).get("learner_only_updates_per_s", float("nan"))
    settle()
    e2e = report.records.get("end_to_end") or bench_end_to_end(args.env, args.e2e_frames, rate)  # the process run
    ray_e2e = bench_end_to_end(args.env, args.e2e_frames, rate, backend="ray")
    b = bench_ray_buffers(args.env)
    report.add(
        f"Ray backend (SAC, {args.env}, UTD 1, {args.e2e_frames} frames, local Ray with 2 CPUs): "
        f"{ray_e2e['env_frames_per_s']:.1f} frames/s against {e2e['env_frames_per_s']:.1f} with processes "
        f"({ray_e2e['env_frames_per_s'] / e2e['env_frames_per_s']:.2f}×); policy lag {ray_e2e['policy_lag_mean']:.2f} "
        f"versions. Learner's data cost per update: local buffer {b['local_ms_per_update']:.2f} ms "
        f"(fetch + extend {b['local_fetch_extend_ms_per_batch']:.1f} ms per batch, sample {b['local_sample_ms']:.2f} ms), "
        f"Ray-hosted buffer {b['hosted_ms_per_update']:.2f} ms",
        ray={"process": e2e, "ray": ray_e2e, "buffers": b},
    )
