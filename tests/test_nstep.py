"""n-step transitions: exact targets from an env whose rewards are known, at every batch edge,
with several envs per worker, through a worker restart; TorchRL's own transform beside ours."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.transforms import MultiStepTransform

import fault_envs  # noqa: F401  (registers Counter-v0)
from collectors.envs import make_env
from collectors.nstep import NStepReturns, episode_ends
from helpers import run
from collectors.replay import episode_returns, make_replay_buffer
from pipeline.checkpoint import Checkpointer, restore_buffer

GAMMA = 0.9
ENV = "fault_envs:Counter-v0"


def expected(observation: torch.Tensor, n: int) -> dict:
    """The n-step transition from each (t, parity) observation of ``Counter``, by hand."""
    t, parity = observation[:, 0].long(), observation[:, 1].long()
    length = torch.where(parity == 0, fault_envs.Counter.TERMINATE_AFTER, fault_envs.Counter.TIME_LIMIT)
    k = torch.minimum(torch.full_like(t, n), length - t)
    reward = torch.tensor([sum(GAMMA**i * (1 + ti + i) for i in range(ki)) for ti, ki in zip(t.tolist(), k.tolist())])
    end = t + k == length
    return {"k": k, "reward": reward.float(), "next_t": t + k,
            "terminated": end & (parity == 0), "truncated": end & (parity == 1)}


def check_targets(rows, n: int) -> None:
    want = expected(rows["observation"], n)
    assert torch.equal(rows["steps_to_next_obs"].reshape(-1), want["k"])
    torch.testing.assert_close(rows["next", "reward"].reshape(-1), want["reward"])
    assert torch.equal(rows["next", "observation"][:, 0].long(), want["next_t"])
    assert torch.equal(rows["next", "observation"][:, 1], rows["observation"][:, 1]), "a window crossed an episode"
    assert torch.equal(rows["next", "terminated"].reshape(-1), want["terminated"])
    assert torch.equal(rows["next", "truncated"].reshape(-1), want["truncated"])
    assert torch.equal(rows["next", "done"].reshape(-1), want["terminated"] | want["truncated"])


def collect(transform, envs: int, steps_per_batch: int, batches: int):
    """Rollouts of ``envs`` Counters in one TorchRL collector, each passed through ``transform``."""
    env = make_env(ENV, envs)
    collector = Collector(env, None, frames_per_batch=envs * steps_per_batch, total_frames=envs * steps_per_batch * batches)
    try:
        return [transform(rollout) for rollout in collector]
    finally:
        collector.shutdown()


@pytest.mark.parametrize("envs, steps_per_batch", [(1, 2), (2, 3), (3, 5), (2, 17)])
def test_windows_across_batch_edges_give_the_hand_computed_targets(envs, steps_per_batch):
    """Batches shorter than, equal to and longer than the window; termination and truncation
    inside windows; each env its own stream; every frame out once, in order, or held."""
    n, batches = 3, 12
    held = torch.multiprocessing.Value("q", 0)
    outs = collect(NStepReturns(n, GAMMA, held=held), envs, steps_per_batch, batches)
    rows = torch.cat([out.reshape(-1) for out in outs if out.batch_size.numel()])
    check_targets(rows, n)
    collected = envs * steps_per_batch * batches
    assert len(rows) + held.value == collected
    assert held.value == envs * n
    per_env = torch.cat([out.reshape(envs, -1) for out in outs if out.batch_size.numel()], -1)
    for stream in per_env:  # each env's transitions are its consecutive steps, none skipped or repeated
        t, last = stream["observation"][:, 0], episode_ends(stream)
        assert (((t[1:] == t[:-1] + 1) & ~last[:-1]) | ((t[1:] == 0) & last[:-1])).all()
        assert len(stream) == steps_per_batch * batches - n


def test_one_step_transitions_are_the_frames_themselves():
    outs = collect(NStepReturns(1, GAMMA), 2, 4, 5)
    check_targets(torch.cat([o.reshape(-1) for o in outs if o.batch_size.numel()]), 1)


def test_torchrl_multistep_transform_bootstraps_from_a_terminal_state():
    """Why ``NStepReturns`` wraps it: TorchRL leaves ``("next", "terminated")`` at the window's
    first step, so a window that ends in a termination looks non-terminal and its target adds
    γᵏ·V(terminal state). Its rewards and next observations agree with ours."""
    transform = MultiStepTransform(3, GAMMA)
    outs = collect(lambda rollout: transform.inv(rollout), 1, 20, 3)
    rows = torch.cat([o for o in outs if o is not None])
    want = expected(rows["observation"], 3)
    torch.testing.assert_close(rows["next", "reward"].reshape(-1), want["reward"])
    assert torch.equal(rows["next", "observation"][:, 0].long(), want["next_t"])
    ends_in_termination = want["terminated"] & (want["k"] > 1)
    assert ends_in_termination.any()
    assert not rows["next", "terminated"].reshape(-1)[ends_in_termination].any(), "TorchRL fixed it: simplify NStepReturns"


def test_each_episode_is_counted_once_among_n_step_transitions():
    n = 3
    outs = collect(NStepReturns(n, GAMMA), 2, 10, 6)
    rows = torch.cat([o.reshape(-1) for o in outs if o.batch_size.numel()])
    last_steps = rows["observation"][:, 0] + 1 == torch.where(rows["observation"][:, 1] == 0, 7, 10)
    assert torch.equal(episode_ends(rows), last_steps)
    assert len(episode_returns(rows)) == int(last_steps.sum()) > 0
    assert rows["next", "done"].sum() > last_steps.sum(), "every window ending at the end is done"


def stored_rows(run_dir: Path, tmp_path: Path):
    checkpoint = Checkpointer(run_dir / "checkpoints").load_latest()
    buffer = make_replay_buffer(checkpoint.buffer["capacity"], 8, tmp_path / "read", n_step=checkpoint.buffer["n_step"])
    restore_buffer(checkpoint, buffer)
    return buffer.storage[torch.arange(len(buffer))]


def test_training_stores_exact_targets_across_workers_batch_edges_and_a_restart(tmp_path, monkeypatch):
    """2 workers × 2 envs, 2 steps per env and batch (shorter than the window), one env raising
    mid-episode: the restarted worker's envs start new episodes and no window joins them."""
    monkeypatch.setenv("FAULT_STEP", "45")
    monkeypatch.setenv("FAULT_ONCE", str(tmp_path / "fault-once"))
    summary = run(
        tmp_path, f"env={ENV}", "replay.n_step=3", f"algo.gamma={GAMMA}", "collector.workers=2",
        "collector.envs_per_worker=2", "collector.frames_per_batch=4", "algo.batch_size=32",
        "init_random_frames=100", "total_frames=600", "eval_every=100000", "checkpoint_every=100000",
    )
    assert summary["exit_code"] == 0 and summary["worker_restarts"] == 1
    assert summary["frames"] >= 600 and summary["updates"] > 0
    rows = stored_rows(Path(summary["run_dir"]), tmp_path)
    check_targets(rows, 3)
    # Each of the 4 envs holds back its last 3 frames, and so did those of the workers restarted.
    assert len(rows) == summary["buffer_size"] and 4 * 3 <= summary["frames"] - len(rows) <= 2 * 4 * 3


def test_a_resumed_run_keeps_its_n_step_and_priorities_and_says_so_when_changed(tmp_path, capsys):
    """Both together: a resume goes on with the stored n-step transitions and the priorities;
    another n_step, discount, priority exponent or offset, or a uniform buffer would not fit
    them, and is refused in one line."""
    import numpy as np

    from pipeline.cli import main

    summary = run(tmp_path, f"env={ENV}", "replay.n_step=2", f"algo.gamma={GAMMA}", "replay.prioritized=true",
                  "algo.batch_size=32", "init_random_frames=100", "total_frames=300", "eval_every=100000")
    run_dir = Path(summary["run_dir"])
    meta = Checkpointer(run_dir / "checkpoints").load_latest().buffer
    assert 0 < meta["priorities"]["marked"] <= meta["write_count"] == summary["buffer_size"]  # the rest at the next sample
    changes = [("replay.n_step=3", "replay.n_step"), ("replay.prioritized=false", "replay.prioritized"),
               ("algo.gamma=0.5", "algo.gamma"), ("replay.alpha=0.7", "replay.alpha"), ("replay.eps=0.01", "replay.eps")]
    for change, field in changes:
        assert main(["train", f"resume={run_dir}", f"env={ENV}", change, "total_frames=800"]) == 2
        assert field in capsys.readouterr().err
    assert main(["train", f"resume={run_dir}", f"env={ENV}", "total_frames=800"]) == 0
    check_targets(stored_rows(run_dir, tmp_path), 2)
    priorities = np.fromfile(Checkpointer(run_dir / "checkpoints").latest() / "buffer/priorities.bin")
    assert len(np.unique(priorities)) > len(priorities) // 2, "the sampled slots took their td errors"
