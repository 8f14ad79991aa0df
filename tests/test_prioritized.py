"""Prioritized replay over the shared buffer: sampling frequencies, weights, priority updates,
new and overwritten slots, the checkpoint, and training with it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from helpers import run
from collectors.replay import anneal_beta, make_replay_buffer
from pipeline.checkpoint import Checkpointer, restore_buffer

ALPHA, BETA, EPS = 0.6, 0.4, 1e-6
PRIORITIES = dict(alpha=ALPHA, beta=BETA, eps=EPS)


def frames(count: int, start: int = 0) -> TensorDict:
    return TensorDict({
        "observation": torch.arange(start, start + count).float().unsqueeze(-1),
        "action": torch.zeros(count, 1),
        ("next", "observation"): torch.zeros(count, 1),
        ("next", "reward"): torch.zeros(count, 1),
        ("next", "done"): torch.zeros(count, 1, dtype=torch.bool),
    }, [count])


def buffer(tmp_path: Path, capacity: int, written: int, batch: int = 64, name: str = "b"):
    replay_buffer = make_replay_buffer(capacity, batch, tmp_path / name, priorities=PRIORITIES)
    replay_buffer.extend(frames(written))
    return replay_buffer


def tree(replay_buffer, slots) -> torch.Tensor:
    return torch.as_tensor(replay_buffer.prioritized_sampler._sum_tree[torch.as_tensor(slots)])


def set_priorities(replay_buffer, priority: torch.Tensor) -> None:
    replay_buffer.sample()  # the learner marks what the workers wrote before it samples
    batch = TensorDict({"index": torch.arange(len(priority)), "td_error": priority}, [len(priority)])
    replay_buffer.update_tensordict_priority(batch)


def chi_square(counts: np.ndarray, p: np.ndarray) -> float:
    expected = counts.sum() * p / p.sum()
    return float(((counts - expected) ** 2 / expected).sum())


#: The chi-square distribution's 0.999 quantile at 49 degrees of freedom.
CHI2_49_999 = 85.35


def test_sampling_frequencies_follow_priority_to_the_alpha(tmp_path):
    np.random.seed(0)
    replay_buffer = buffer(tmp_path, 50, 50, batch=10_000)
    priority = torch.linspace(0.05, 4.0, 50)
    set_priorities(replay_buffer, priority)
    counts = np.zeros(50)
    for _ in range(20):
        np.add.at(counts, replay_buffer.sample()["index"].numpy(), 1)
    p = (priority.double().numpy() + EPS) ** ALPHA
    assert chi_square(counts, p) < CHI2_49_999
    assert chi_square(counts, p ** (1 / ALPHA)) > 10 * CHI2_49_999, "the test tells alpha=1 from alpha=0.6"
    assert chi_square(counts, np.ones(50)) > 10 * CHI2_49_999, "and from uniform sampling"


def test_weights_are_p_over_min_p_to_the_minus_beta(tmp_path):
    replay_buffer = buffer(tmp_path, 50, 50, batch=512)
    priority = torch.linspace(0.05, 4.0, 50)
    set_priorities(replay_buffer, priority)
    for beta in (0.4, 0.7, 1.0):
        replay_buffer.prioritized_sampler.beta = beta
        sample = replay_buffer.sample()
        p = (priority[sample["index"]].double() + EPS) ** ALPHA
        want = (p / (priority.min().double() + EPS) ** ALPHA) ** -beta
        torch.testing.assert_close(sample["priority_weight"].double(), want, rtol=1e-5, atol=1e-7)
        assert sample["priority_weight"].max() <= 1.0 + 1e-6


def test_beta_anneals_from_its_start_to_one_at_the_end(tmp_path):
    replay_buffer = buffer(tmp_path, 50, 50)
    for progress, beta in ((0.0, 0.4), (0.5, 0.7), (1.0, 1.0), (1.3, 1.0)):
        anneal_beta(replay_buffer, 0.4, progress)
        assert replay_buffer.prioritized_sampler.beta == pytest.approx(beta)


def test_sampled_slots_take_their_td_error_and_new_frames_the_largest_priority(tmp_path):
    replay_buffer = buffer(tmp_path, 100, 40)
    sample = replay_buffer.sample()
    sample["td_error"] = torch.rand(len(sample)) * 3
    sample["td_error"][0] = 7.0
    replay_buffer.update_tensordict_priority(sample)
    last = {int(i): float(e) for i, e in zip(sample["index"], sample["td_error"])}  # a slot drawn twice: its last
    slots = torch.tensor(list(last))
    torch.testing.assert_close(tree(replay_buffer, slots), (torch.tensor(list(last.values())) + EPS) ** ALPHA)
    replay_buffer.extend(frames(5, start=40))
    replay_buffer.sample()
    torch.testing.assert_close(tree(replay_buffer, range(40, 45)), torch.full((5,), (7.0 + EPS) ** ALPHA))


def test_slots_overwritten_past_a_full_buffer_take_the_largest_priority(tmp_path):
    replay_buffer = buffer(tmp_path, 20, 20)
    priority = torch.full((20,), 0.1)
    priority[12] = 3.0
    set_priorities(replay_buffer, priority)
    replay_buffer.extend(frames(5, start=20))  # slots 0-4 wrap around
    replay_buffer.sample()
    top, low = (3.0 + EPS) ** ALPHA, (0.1 + EPS) ** ALPHA
    torch.testing.assert_close(tree(replay_buffer, range(5)), torch.full((5,), top))
    torch.testing.assert_close(tree(replay_buffer, [5, 11, 19]), torch.full((3,), low))
    assert replay_buffer.storage[torch.arange(5)]["observation"].squeeze(-1).tolist() == [20, 21, 22, 23, 24]


def test_priorities_survive_a_checkpoint_and_sample_as_before(tmp_path):
    saved = buffer(tmp_path, 30, 45, batch=16)  # past a wrap-around
    set_priorities(saved, torch.rand(30) * 2)
    saved.extend(frames(3, start=45))  # written, not yet marked: the next sample marks them
    checkpointer = Checkpointer(tmp_path / "checkpoints")
    checkpointer.save(48, {"learner": {}, "progress": {}}, saved)
    restored = make_replay_buffer(30, 16, tmp_path / "restored", priorities=PRIORITIES)
    restore_buffer(checkpointer.load_latest(), restored)
    assert torch.equal(tree(restored, range(30)), tree(saved, range(30)))
    assert restored.prioritized_sampler._max_priority[0] == pytest.approx(float(saved.prioritized_sampler._max_priority[0]))
    for replay in (saved, restored):
        np.random.seed(5)
        replay.extend(frames(4, start=48))
        replay.indices = replay.sample()["index"]
    assert torch.equal(saved.indices, restored.indices)


def test_a_checkpoint_between_a_sample_and_its_updates_keeps_new_frames_at_the_top(tmp_path):
    """Batches drawn ahead are updated after the frames that overwrote their slots were written;
    the sample after them marks those frames with the largest priority, checkpoint or not."""
    replay_buffer = buffer(tmp_path, 20, 20, batch=20)
    priority = torch.full((20,), 0.1)
    priority[12] = 3.0
    set_priorities(replay_buffer, priority)
    drawn = replay_buffer.sample()  # the batches ahead
    replay_buffer.extend(frames(5, start=20))  # slots 0-4 wrap around
    Checkpointer(tmp_path / "checkpoints").save(25, {"learner": {}, "progress": {}}, replay_buffer)
    drawn["td_error"] = torch.full((20,), 0.01)
    replay_buffer.update_tensordict_priority(drawn)
    replay_buffer.sample()
    torch.testing.assert_close(tree(replay_buffer, range(5)), torch.full((5,), (3.0 + EPS) ** ALPHA))


def test_torchrl_state_dict_round_trip_keeps_the_priorities(tmp_path):
    """TorchRL code that saves a buffer with ``state_dict()`` gets its priorities back."""
    saved = buffer(tmp_path, 30, 30, batch=16)
    set_priorities(saved, torch.rand(30) * 2)
    saved.extend(frames(4, start=30))
    restored = make_replay_buffer(30, 16, tmp_path / "restored", priorities=PRIORITIES)
    restored.load_state_dict(saved.state_dict())
    assert torch.equal(tree(restored, range(30)), tree(saved, range(30)))
    for replay in (saved, restored):
        np.random.seed(3)
        replay.indices = replay.sample()["index"]
    assert torch.equal(saved.indices, restored.indices)
    assert torch.equal(tree(restored, range(30)), tree(saved, range(30)))  # the 4 new frames marked alike


def test_a_checkpoint_with_negative_priorities_is_refused_for_the_one_before(tmp_path, caplog):
    import hashlib

    saved = buffer(tmp_path, 30, 30)
    checkpointer = Checkpointer(tmp_path / "checkpoints")
    checkpointer.save(10, {"learner": {}, "progress": {}}, saved)
    path = checkpointer.save(30, {"learner": {}, "progress": {}}, saved)
    bad = np.fromfile(path / "buffer/priorities.bin", dtype=np.float64)
    bad[3] = -1.0
    bad.tofile(path / "buffer/priorities.bin")
    manifest = json.loads((path / "MANIFEST.json").read_text())  # a crafted folder: its hashes agree
    manifest["files"]["buffer/priorities.bin"]["sha256"] = hashlib.sha256(bad.tobytes()).hexdigest()
    (path / "MANIFEST.json").write_text(json.dumps(manifest))
    assert checkpointer.load_latest().path.name == "step-000000000010"
    assert "negative or non-finite priorities" in caplog.text


def test_a_torchrl_loss_trains_on_n_step_prioritized_replay(tmp_path):
    """TorchRL's SACLoss through ``loss=``: it reads ``steps_to_next_obs`` and ``priority_weight``
    and writes ``td_error`` by TorchRL's own conventions."""
    summary = run(tmp_path, "loss=torchrl.objectives:SACLoss", "replay.prioritized=true", "replay.n_step=3",
                  "total_frames=600", "eval_every=100000")
    assert summary["exit_code"] == 0 and summary["updates"] > 0
    priorities = np.fromfile(Path(summary["checkpoint"]) / "buffer/priorities.bin")
    assert len(np.unique(priorities)) > len(priorities) // 2
