"""``offpolicy bench``: every part measures something and lands in the JSON, Markdown and plot."""

from __future__ import annotations

import argparse
import json

import pytest
import torch

from pipeline.bench.learner import ACT_DIM, OBS_DIM, floor_markdown, matmul_floor
from pipeline.cli import main
from pipeline.config import compose


def test_the_matmul_floor_counts_every_matmul_of_a_sac_update():
    floor = matmul_floor("sac", 256, torch.device("cpu"), compiled=False, rounds=1)
    hidden = 256 * 256
    actor = OBS_DIM * 256 + hidden + 256 * 2 * ACT_DIM  # (loc, scale)
    critic = (OBS_DIM + ACT_DIM) * 256 + hidden + 256
    forward = 2 * actor + 6 * critic  # π(s'), π(s); two critics each on (s', a'), (s, a) and (s, ã)
    backward = (
        2 * (critic + hidden + 256)  # the critics on (s, a): weights, and inputs past the first layer
        + actor + hidden + 256 * 2 * ACT_DIM  # the actor: weights, and inputs past the first layer
        + 2 * critic  # the critics in the actor's term: inputs only, down to ã
    )
    assert floor["gflop"] == pytest.approx(2 * 256 * (forward + backward) / 1e9, rel=1e-12)
    assert floor["matmuls"] == 28 and floor["bound_updates_per_s"] > 0 and floor["updates_per_s"] > 0
    assert 0 < floor["fraction_of_bound"] and "| sac | 256 | cpu | 28 | 0.582 |" in floor_markdown([floor])


def test_the_free_env_is_the_real_one_to_torchrl():
    """Its specs, keys and shapes are the real env's, so that the collector's floor over it is the
    cost of collecting from the real env less the simulator's."""
    from torchrl.envs.utils import check_env_specs

    from pipeline.bench.collection import _FreeEnv, collection_ceiling

    check_env_specs(_FreeEnv("Pendulum-v1", 4))
    assert collection_ceiling(10_000, 4, 400.0) == pytest.approx(400 / 800)  # 4 steps of 100 µs, then 400 µs


@pytest.mark.slow  # three fresh processes (25 s on 2 cores); test_quick_bench_writes_every_part runs them too
def test_the_collector_floor_and_the_workers_policy_are_timed_in_fresh_processes():
    from pipeline.bench.collection import collector_floor, policy_forward_us

    assert collector_floor("Pendulum-v1", 4, 64, seconds=0.3) > 0
    assert collector_floor("Pendulum-v1", 4, 64, seconds=0.3, track_traj_ids=False) > 0
    policy_us, mlp_us = policy_forward_us("Pendulum-v1", 4, seconds=0.3)
    assert 0 < mlp_us < policy_us, "the policy is its MLP and more"


@pytest.mark.slow
def test_quick_bench_writes_every_part(tmp_path):
    out = tmp_path / "bench"
    argv = ["bench", "--quick", "--algos", "sac", "--env", "Pendulum-v1", "--repeats", "2", "--e2e-frames", "1200",
            "--json", f"{out}.json", "--md", f"{out}.md", "--plot", f"{out}.png"]
    assert main(argv) == 0
    report = json.loads((tmp_path / "bench.json").read_text())
    assert report["simulator_steps_per_s"] > 1000
    assert {(r["workers"], r["envs_per_worker"], r["sync"]) for r in report["collection"]} >= {(1, 1, False), (2, 32, False)}
    default = compose([]).collector  # the machine's choice (pipeline/machine.py), in its own batches
    shapes = {(r["workers"], r["envs_per_worker"], r["frames_per_batch"]) for r in report["collection"]}
    assert (default.workers, default.envs_per_worker, default.frames_per_batch) in shapes
    assert all(r["frames_per_s"] > 0 and 0 < r["efficiency"] and r["simulator_steps_per_s"] > 1000 and 0 < r["cpu_efficiency"] for r in report["collection"])
    assert all(r["concurrent_simulator_steps_per_s"] > 1000 and r["efficiency_vs_concurrent"] > 0 for r in report["collection"])
    floor = report["collector_floor"]
    assert (floor["envs_per_worker"], floor["frames_per_batch"]) == (default.envs_per_worker, default.frames_per_batch)
    assert floor["us_per_step"] > 0 and floor["default_efficiency"] < floor["ceiling"] < 1, "a ceiling the workers pass is no ceiling"
    assert floor["us_per_step_without_traj_ids"] > 0 and floor["default_efficiency"] < floor["ceiling_without_traj_ids"] < 1
    assert floor["default_efficiency"] < floor["ceiling_with_policy"] < floor["ceiling_with_mlp"] < floor["ceiling_without_traj_ids"]
    assert {(r["impl"], r["algo"]) for r in report["learner"]} == {("offpolicy", "sac"), ("torchrl", "sac"), ("torchrl-sota", "sac")}
    assert [(f["algo"], f["batch_size"]) for f in report["matmul_floor"]] == [("sac", 256)]
    e2e = report["end_to_end"]
    assert e2e["updates_per_s"] > 0 and e2e["weight_push_ms_median"] > 0 and e2e["utd_ratio"] > 0.9
    assert (e2e["workers"], e2e["envs_per_worker"], e2e["frames_per_batch"], e2e["frames"]) == (
        default.workers, default.envs_per_worker, default.frames_per_batch, 1200)
    assert e2e["compiled"] is False  # 944 updates: too few to pay for a compilation
    assert e2e["learner_threads"] >= 1 and e2e["learner_only_same_threads_updates_per_s"] > 0
    assert e2e["learner_only_before_updates_per_s"] > 0 and e2e["fraction_of_learner_only_around"] > 0
    assert e2e["updates_per_s_steady"] > 0 and e2e["fraction_of_learner_only_around_steady"] > 0
    steady = sorted(r["updates_per_s_steady"] for r in e2e["rounds"])
    assert len(steady) == 2 and e2e["updates_per_s_steady"] == steady[0], "two interleaved rounds, the lower middle reported"
    assert "simulator limit" in (tmp_path / "bench.md").read_text()
    assert (tmp_path / "bench.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    "args, culprit",
    [
        ("bench --repeats 0", "--repeats"),
        ("bench --repeats x", "--repeats"),
        ("bench --parts simulator,colection", "'colection'"),
        ("bench --algos sac,sac2", "'sac2'"),
        ("bench --batch-sizes 256,0", "--batch-sizes"),
        ("bench --threads -1", "--threads"),
        ("bench --e2e-frames 256", "--e2e-frames"),
        ("bench --e2e-shapes 1x0", "--e2e-shapes"),
        ("bench --e2e-shapes 16", "--e2e-shapes"),
        ("bench --parts simulator --env NoSuchEnv-v0", "NoSuchEnv-v0"),
        ("bench --parts collection --env CartPole-v1", "CartPole-v1"),  # a discrete action space
        ("learning --algos sac_v2", "'sac_v2'"),
        ("learning --seeds 0,one", "--seeds"),
        ("learning --seeds 0,0", "--seeds"),
        ("learning --seeds 0,-1", "--seeds"),
        ("bench --parts learner --json /nonexistent/bench.json", "--json"),
        ("bench --parts learner --md /nonexistent/bench.md", "--md"),
        ("bench --parts peers --sota-sac /nonexistent", "--sota-sac"),
        ("bench --parts peers --peer-rounds 0", "--peer-rounds"),
        ("learning --envs NoSuchEnv-v0", "NoSuchEnv-v0"),
        ("learning --grid no-such-grid", "--grid"),
        ("learning --grid mujoco-suite --envs Pendulum-v1", "Pendulum-v1"),
    ],
)
def test_bad_input_is_one_line_naming_the_culprit(args, culprit, capsys):
    with pytest.raises(SystemExit) as exit:
        main(args.split())
    assert exit.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and culprit in err, err


def test_simulator_part_alone(tmp_path):
    """``--parts`` selects: the simulator limit alone runs in seconds and writes only its key."""
    argv = ["bench", "--quick", "--parts", "simulator", "--env", "Pendulum-v1", "--json", str(tmp_path / "b.json")]
    assert main(argv) == 0
    report = json.loads((tmp_path / "b.json").read_text())
    assert report["simulator_steps_per_s"] > 1000
    assert not {"collection", "learner", "end_to_end"} & set(report)


def test_replay_part_times_uniform_and_prioritized_side_by_side():
    from pipeline.bench.replay import bench_replay

    result = bench_replay("ddpg", 64, frames=2000, rounds=2, updates_per_round=5)
    assert result["uniform_updates_per_s"] > 0 and result["prioritized_updates_per_s"] > 0
    assert len(result["rounds"]["uniform"]) == len(result["rounds"]["prioritized"]) == 2


def test_the_collector_options_part_times_each_option_in_two_rounds(monkeypatch):
    from pipeline.bench import collection
    from pipeline.bench.measure import Report

    calls = []

    def floor(env_id, envs, frames_per_batch, seconds, **options):
        calls.append(options)
        return 100.0 + len(calls)

    monkeypatch.setattr(collection, "collector_floor", floor)
    report = Report()
    collection.options_part(argparse.Namespace(env="Pendulum-v1", quick=True), report)
    assert calls == [*collection.COLLECTOR_OPTIONS.values()] * 2
    assert report.records["collector_options"]["track_traj_ids=False"] == [103.0, 109.0]
    assert "| track_traj_ids=False | 103 | 109 |" in report.sections[-1]


def test_the_end_to_end_shapes_replace_its_set_ups_and_interleave(monkeypatch):
    from pipeline.bench import e2e
    from pipeline.bench.measure import Report

    runs = []

    def run(env_id, frames, rate, **kwargs):
        runs.append(kwargs)
        return {**kwargs, "updates_per_s_steady": float(len(runs)), "env_frames_per_s": 1.0, "env_frames_per_s_steady": 1.0}

    monkeypatch.setattr(e2e, "bench_end_to_end", run)
    monkeypatch.setattr(e2e, "_end_to_end_line", lambda e, sb3, quick: f"{e['workers']}x{e['envs_per_worker']}")
    args = argparse.Namespace(env="Pendulum-v1", quick=True, repeats=2, e2e_frames=1000, e2e_compile=True,
                              e2e_shapes=[(1, 16), (1, 64)])
    report = Report()
    e2e.part(args, report)
    assert [(r["envs_per_worker"], r["compile"]) for r in runs] == [(16, True), (64, True)] * 2
    assert report.sections[1:] == ["1x16", "1x64"] and "end_to_end" not in report.records
    assert [r["updates_per_s_steady"] for r in report.records["end_to_end_1x64"]["rounds"]] == [2.0, 4.0]


def test_simulators_at_once_are_measured_together_and_end():
    """The hardware ceiling for k workers: k raw simulators stepping at the same time."""
    import multiprocessing

    from pipeline.bench.simulator import simulate_together

    assert simulate_together("Pendulum-v1", 2, 0.5) > 1000
    assert not multiprocessing.active_children()


def _exit_without_a_result(queue, code: int) -> None:
    import os

    os._exit(code)


@pytest.mark.parametrize("code", [0, pytest.param(3, marks=pytest.mark.slow)])  # an exit code 0 is the subtler case
def test_a_measuring_process_that_dies_is_an_error_not_a_wait(code):
    import multiprocessing

    from pipeline.bench.simulator import in_fresh_processes

    with pytest.raises(RuntimeError, match=f"the floor: a process exited with code {code} and no result"):
        in_fresh_processes(_exit_without_a_result, (code,), "the floor", processes=2)
    assert not multiprocessing.active_children()


def test_a_bad_set_up_stops_the_learning_grid_before_any_run_trains(tmp_path, capsys):
    """TD3 reads algo.policy_delay and DDPG does not: the grid stops before TD3's run starts."""
    with pytest.raises(SystemExit) as exit:
        main(["learning", "--envs", "Pendulum-v1", "--algos", "td3,ddpg", "--frames", "1200", "--out", str(tmp_path),
              "algo.policy_delay=3"])
    assert exit.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "algo=ddpg" in err and "algo.policy_delay" in err, err
    assert not list(tmp_path.iterdir()), "no run may start"


@pytest.mark.slow
def test_the_compile_bench_finds_a_warm_compilation_cheaper_than_a_cold_one():
    from pipeline.bench.compilation import bench_compile

    c = bench_compile("Pendulum-v1", updates=50)
    assert 0 < c["compile_warm_s"] < c["compile_cold_s"], c
    assert c["update_ms_eager"] > 0 and c["update_ms_compiled"] > 0, c
