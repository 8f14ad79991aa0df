"""The defaults the machine chooses: the collection shape from the core count, compilation from
the run's length and device; a value given is kept, and the start-up line says what was chosen."""

from __future__ import annotations

import logging

import pytest
from omegaconf import OmegaConf

import pipeline.machine as machine
from pipeline.config import ConfigError, compose
from tests.helpers import run


@pytest.mark.parametrize("cores, workers", [(1, 1), (2, 1), (15, 1), (16, 2), (64, 8)])
def test_the_shape_follows_the_core_count(monkeypatch, cores, workers):
    monkeypatch.setattr(machine, "cores", lambda: cores)
    cfg = compose([])
    assert (cfg.collector.workers, cfg.collector.envs_per_worker) == (workers, machine.ENVS_PER_WORKER)
    assert cfg.collector.frames_per_batch % cfg.collector.envs_per_worker == 0


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An Inductor cache of the test's own: empty, as on a fresh machine."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    return tmp_path / "inductor"


@pytest.mark.parametrize("margin, compiled", [(-1, False), (0, True), (1_000_000, True)])
@pytest.mark.parametrize("warm", [False, True])
def test_a_cpu_learner_compiles_when_the_run_pays_for_it(cache, margin, compiled, warm):
    """The updates needed are fewer when the same update was compiled into the cache before."""
    if warm:
        marker = machine.compiled_marker(compose(["device=cpu", "compile=false"]))
        marker.parent.mkdir(parents=True)
        marker.touch()
    frames = 1_000 + machine.compile_updates(warm) + margin  # the default init_random_frames first
    assert compose([f"total_frames={frames}", "device=cpu"]).compile is compiled
    assert machine.compile_updates(True) < machine.compile_updates(False)


def test_an_update_compiled_before_is_one_of_the_same_shapes(cache):
    key = machine.compile_key
    assert key(compose(["device=cpu"])) == key(compose(["device=cpu", "seed=3", "total_frames=50000"]))
    assert key(compose(["device=cpu"])) != key(compose(["device=cpu", "env=HalfCheetah-v5"]))
    assert key(compose(["device=cpu"])) != key(compose(["device=cpu", "algo.width=64"]))
    assert key(compose(["device=cpu"])) != key(compose(["device=cpu", "algo.log_sigma_bounds=[-20,2]"]))
    hopper = ["device=cpu", "env=Hopper-v5"]  # its observation is 12 values with the x position kept
    assert key(compose(hopper)) != key(compose([*hopper, "+env_kwargs.exclude_current_positions_from_observation=false"]))


def test_the_updates_counted_are_the_runs_own(cache):
    """Half an update a frame halves the updates that pay for the compilation."""
    frames = 1_000 + machine.compile_updates(False)
    assert compose([f"total_frames={frames}", "device=cpu"]).compile is True
    assert compose([f"total_frames={frames}", "utd_ratio=0.5", "device=cpu"]).compile is False
    assert compose([f"total_frames={frames}", "init_random_frames=15000", "device=cpu"]).compile is False


def test_values_given_are_kept():
    cfg = compose(["collector.workers=3", "collector.envs_per_worker=2", "compile=false", "total_frames=500000"])
    assert (cfg.collector.workers, cfg.collector.envs_per_worker, cfg.compile) == (3, 2, False)
    assert cfg.machine_choice == ""


def test_the_choices_are_said_in_one_line(monkeypatch, cache):
    monkeypatch.setattr(machine, "cores", lambda: 2)
    cfg = compose(["collector.workers=2", f"total_frames={2_000 + machine.compile_updates(False)}", "device=cpu"])
    assert cfg.machine_choice == (f"chosen for 2 cores: collector.envs_per_worker={machine.ENVS_PER_WORKER} "
                                  "compile=true (each can be set on the command line)")


@pytest.mark.parametrize("override, field", [
    ("collector.workers=-1", "collector.workers"),
    ("collector.envs_per_worker=-2", "collector.envs_per_worker"),
    ("collector.frames_per_batch=101", "collector.frames_per_batch"),  # not whole steps of the envs
])
def test_bad_values_still_name_their_field(override, field):
    with pytest.raises(ConfigError, match=f"^{field}"):
        compose([override])


def test_the_default_shape_trains_and_the_run_folder_keeps_the_choices(tmp_path, caplog):
    """The choices are said at start-up and written to config.yaml, so that a resume on another
    machine keeps the shape."""
    with caplog.at_level(logging.INFO, logger="offpolicy"):
        summary = run(tmp_path, "collector.workers=0", "collector.envs_per_worker=0", "collector.frames_per_batch=256",
                      "compile=null", "total_frames=1600")
    assert len([r for r in caplog.records if r.getMessage().startswith("chosen for")]) == 1
    assert summary["exit_code"] == 0 and summary["updates"] >= 1000
    saved = OmegaConf.load(tmp_path / "run" / "config.yaml")
    assert (saved.collector.workers, saved.collector.envs_per_worker, saved.compile) == (
        max(1, machine.cores() // machine.CORES_PER_WORKER), machine.ENVS_PER_WORKER, False)
