"""``offpolicy bench --parts checkpoint``: a checkpoint's write, verification and restore times."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch

from pipeline.bench.measure import Report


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


def part(args, report: Report) -> None:
    """A checkpoint's write, verification and restore times."""
    c = bench_checkpoint(args.env, args.checkpoint_frames)
    report.add(f"Checkpoint of {c['frames']:,} {args.env} frames ({c['bytes'] / 2**20:.0f} MiB): written and "
               f"hashed in {c['write_s']:.2f} s, verified (sha256 of every file) in {c['verify_s']:.2f} s, "
               f"buffer restored in {c['restore_s']:.2f} s", checkpoint=c)
