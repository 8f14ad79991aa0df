"""The shared buffer's write path: what a worker's collector hands it is stored frame by frame."""

from __future__ import annotations

import pytest
import torch
from tensordict import LazyStackedTensorDict, TensorDict

from collectors.replay import BatchesAhead, make_replay_buffer

ENVS, STEPS = 4, 5


def rollout_steps() -> list[TensorDict]:
    """What TorchRL's collector stacks: one [envs] TensorDict per step, with a nested "next"."""
    return [
        TensorDict(
            {
                "observation": torch.full((ENVS, 3), float(t)) + torch.arange(ENVS)[:, None] / 10,
                "action": torch.zeros(ENVS, 2),
                "next": {"observation": torch.zeros(ENVS, 3), "reward": torch.full((ENVS, 1), float(t))},
            },
            [ENVS],
        )
        for t in range(STEPS)
    ]


def test_torchrl_flattens_its_rollout_into_one_tensordict_per_frame():
    """Why ``FrameReplayBuffer.extend`` densifies first: given a replay buffer, TorchRL 0.14.1's
    single-process ``Collector`` hands over a lazy stack over time, and flattening [envs, time]
    unbinds it into a TensorDict per frame (per-frame select and re-stack were two thirds of the
    time of such a collector over 64 envs)."""
    lazy = LazyStackedTensorDict.lazy_stack(rollout_steps(), dim=-1)
    flat = lazy.reshape(-1)
    assert isinstance(flat, LazyStackedTensorDict) and len(flat.tensordicts) == ENVS * STEPS


def test_a_lazy_rollout_is_stored_as_its_dense_equivalent_env_by_env(tmp_path, monkeypatch):
    steps = rollout_steps()
    lazy_rb = make_replay_buffer(100, 8, tmp_path / "lazy")
    dense_rb = make_replay_buffer(100, 8, tmp_path / "dense")
    reached_storage, write = [], lazy_rb.storage.set

    def recording_write(cursor, data, **kwargs):
        reached_storage.append(type(data))
        return write(cursor, data, **kwargs)

    monkeypatch.setattr(lazy_rb.storage, "set", recording_write)
    lazy_rb.extend(LazyStackedTensorDict.lazy_stack(steps, dim=-1))
    assert reached_storage == [TensorDict]  # one dense write, no per-frame stack
    dense_rb.extend(torch.stack(steps, dim=-1))
    stored, expected = lazy_rb.storage[: ENVS * STEPS], dense_rb.storage[: ENVS * STEPS]
    assert len(lazy_rb) == ENVS * STEPS
    assert (stored == expected).all()
    # env-major: env 0's five steps first, as the dense [envs, time] rollout flattens
    assert stored["next", "reward"][:STEPS].squeeze(-1).tolist() == list(map(float, range(STEPS)))
    assert torch.allclose(stored["observation"][STEPS:2 * STEPS, 0], torch.arange(STEPS) + 0.1)


def test_reads_see_every_write_and_a_loaded_buffer_through_the_plain_views(tmp_path):
    rb = make_replay_buffer(100, 8, tmp_path / "live")
    rb.extend(torch.stack(rollout_steps(), dim=-1))
    assert len(rb.sample()) == 8  # the views exist from here on
    rb.extend(torch.stack(rollout_steps(), dim=-1)[:1].apply(lambda t: t + 100))
    later = rb.storage[ENVS * STEPS : ENVS * STEPS + STEPS]
    assert later["observation"][:, 0].tolist() == [100.0 + t for t in range(STEPS)]
    assert type(later["observation"]) is torch.Tensor
    assert "_views" not in rb.storage.__getstate__(), "the workers get the storage, never a copy of its memory"

    rb.dumps(tmp_path / "saved")
    other = make_replay_buffer(100, 8, tmp_path / "other")
    other.extend(torch.stack(rollout_steps(), dim=-1).apply(lambda t: t - 7))
    other.sample()
    other.loads(tmp_path / "saved")
    assert len(other) == len(rb) and (other.storage[: len(rb)] == rb.storage[: len(rb)]).all()


def test_a_sampled_index_reads_what_tensordict_indexing_reads(tmp_path):
    """The sampler's index takes a gather per key, built into a TensorDict without checks: the
    same keys, values, dtypes and nested batch sizes as indexing the storage, and an index past
    what was written still raises."""
    rb = make_replay_buffer(100, 8, tmp_path / "rb")
    frames = torch.stack(rollout_steps(), dim=-1).reshape(-1)
    frames["collector", "traj_ids"] = torch.arange(ENVS * STEPS)[:, None]
    frames["done"] = torch.arange(ENVS * STEPS)[:, None] % 3 == 0
    rb.extend(frames)
    index = torch.tensor([3, 0, 19, 3, 7])
    gathered, expected = rb.storage.get(index), frames[index]
    assert set(gathered.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert gathered.get(key).dtype == expected.get(key).dtype
        assert torch.equal(gathered.get(key), expected.get(key)), key
    assert gathered.batch_size == gathered["next"].batch_size == gathered["collector"].batch_size == (5,)
    assert len(rb.sample()) == 8
    with pytest.raises((IndexError, RuntimeError)):  # a row allocated but never written
        rb.storage.get(torch.tensor([ENVS * STEPS]))


def test_the_learner_batches_are_cut_from_one_sample_of_several(tmp_path):
    """``replay.sample_ahead``: one gather serves that many updates, each batch its own rows."""
    rb = make_replay_buffer(1000, 4 * 8, tmp_path / "rb")
    rb.extend(TensorDict({"observation": torch.arange(500.0)[:, None]}, [500]))
    samples = []
    original = rb.sample
    rb.sample = lambda: samples.append(1) or original()
    sample = BatchesAhead(rb, 8)
    batches = [sample() for _ in range(5)]
    assert len(samples) == 2  # the fifth batch starts the second sample
    assert all(b.batch_size == (8,) for b in batches)
    rows = [tuple(b["observation"].flatten().tolist()) for b in batches[:4]]
    assert len(set(rows)) == 4  # four different batches, not one handed out four times
    assert all(0 <= x < 500 for r in rows for x in r)
