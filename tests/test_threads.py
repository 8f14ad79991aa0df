"""The learner's thread count follows the update times: fewer threads when they are faster (a
busy machine), back to more when the machine is quiet again; a fixed count never moves."""

from __future__ import annotations

import time

import pytest
import torch

from pipeline.threads import ThreadTuner


@pytest.fixture(autouse=True)
def keep_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _update(slow_at: dict[int, float]):
    """An update whose wall time depends on the thread count it runs at."""
    def update(batch):
        time.sleep(slow_at[torch.get_num_threads()])
        return batch
    return update


def _run(tuner: ThreadTuner, update, seconds: float, until=lambda: False) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not until():
        assert tuner.run(update, 7) == 7


def test_the_faster_count_is_kept_and_measured_again_later():
    tuner = ThreadTuner([2, 1], probe_s=0.05, period_s=0.3, warmup=2)
    tuner.apply()
    busy = _update({2: 0.006, 1: 0.001})  # the extra thread spins while the cores are taken
    _run(tuner, busy, 5.0, until=lambda: tuner.used[1] > 0 and not tuner.probing)
    assert tuner.current == 1 == torch.get_num_threads()
    _run(tuner, busy, 0.1)  # kept between probes
    assert tuner.current == 1 == torch.get_num_threads()
    quiet = _update({2: 0.001, 1: 0.006})
    _run(tuner, quiet, 5.0, until=lambda: tuner.current == 2 and not tuner.probing)  # at the next probe
    assert tuner.current == 2 == torch.get_num_threads()
    assert tuner.used[1] > 0 and tuner.used[2] > 0


def test_a_load_that_starts_between_probes_is_met_at_once():
    """The next periodic probe is far off; updates at the kept count turning several times
    slower (another process took a core) start one now, and drift under that factor does not."""
    tuner = ThreadTuner([2, 1], probe_s=0.05, period_s=1000.0, warmup=2)
    tuner.apply()
    _run(tuner, _update({2: 0.004, 1: 0.012}), 5.0, until=lambda: tuner.used[1] > 0 and not tuner.probing)
    assert tuner.current == 2
    probed = tuner.used[1]
    _run(tuner, _update({2: 0.006, 1: 0.012}), 0.5)  # 1.5 times slower: no probe
    assert tuner.used[1] == probed and tuner.current == 2
    start = time.monotonic()
    _run(tuner, _update({2: 0.04, 1: 0.004}), 5.0, until=lambda: tuner.current == 1 and not tuner.probing)
    assert tuner.current == 1 == torch.get_num_threads() and time.monotonic() - start < 2.0


def test_a_fixed_count_never_changes():
    tuner = ThreadTuner([1], probe_s=0.01, period_s=0.0, warmup=0)
    tuner.apply()
    _run(tuner, _update({1: 0.001, 2: 0.0}), 0.2)
    assert tuner.current == 1 == torch.get_num_threads() and set(tuner.used) == {1}


def test_a_count_set_elsewhere_is_put_back_before_the_next_update():
    """TorchRL's collector sets the count when it starts workers."""
    tuner = ThreadTuner([1], warmup=0)
    torch.set_num_threads(2)
    tuner.run(_update({1: 0.0, 2: 0.0}), None)
    assert torch.get_num_threads() == 1


def _cpu_s_by_thread() -> dict[int, float]:
    import psutil

    return {t.id: t.user_time + t.system_time for t in psutil.Process().threads()}


@pytest.mark.slow  # compiling SAC takes 45-55 s of the default run on 2 cores; the tuner's eager tests stay in it
@pytest.mark.skipif(torch.get_num_threads() < 2, reason="one intra-op thread: nothing to tune")
def test_a_compiled_learner_runs_on_the_count_set_after_it_compiled():
    """The tuner takes a compiled learner off a second thread that only spins on a busy machine:
    the compiled kernels must not keep the count they were compiled at."""
    import threading

    from pipeline.bench.learner import make_bench_learner, synthetic_batch

    torch.set_num_threads(2)
    learner = make_bench_learner("sac", "offpolicy", True, torch.device("cpu"), width=64)
    batch = synthetic_batch(256, torch.device("cpu"))
    for _ in range(3):  # compiled at 2 threads, forward and backward
        learner.update(batch)
    torch.set_num_threads(1)
    learner.update(batch)
    before = _cpu_s_by_thread()
    for _ in range(100):
        learner.update(batch)
    after = _cpu_s_by_thread()
    main = threading.get_native_id()
    others = sum(after[t] - before.get(t, 0.0) for t in after if t != main)
    assert others < 0.1 * (after[main] - before[main]), f"other threads ran {others:.2f} s at 1 thread"
