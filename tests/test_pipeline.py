"""End-to-end: the CLI's bad-input errors, short real trainings, resume, the TorchRL plug-in."""

from __future__ import annotations

import fcntl
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pipeline.checkpoint import Checkpointer, load_state
from pipeline.cli import main
from helpers import FAST, SUMMARY_KEYS, children, run

@pytest.mark.parametrize(
    "override, field",
    [
        ("env=NoSuchEnv-v0", "env"),
        ("env=CartPole-v1", "env"),
        ("algo=a2c", "algo"),
        ("algo.lrr=0.1", "algo.lrr"),
        ("tota_frames=10", "tota_frames"),
        ("total_frames=0", "total_frames"),
        ("algo.batch_size=-1", "algo.batch_size"),
        ("replay.capacity=100", "algo.batch_size"),
        ("replay.sample_ahead=0", "replay.sample_ahead"),
        ("loss=no_such_pkg.mod:Loss", "loss"),
        ("loss=torch.nn:Linear", "loss"),
        ("threads=-1", "threads"),
        ("collector.nice=20", "collector.nice"),
        ("seed=-1", "seed"),
        ("init_random_frames=20000", "total_frames"),  # no update would ever run
        ("algo.lr=inf", "algo.lr"),
        ("algo=td3 algo.exploration_noise=-0.1", "algo.exploration_noise"),
        ("+algo.policy_delay=3", "algo.policy_delay"),  # a TD3 field: SAC would drop it
        ("algo=td3 +algo.alpha_init=0.5", "algo.alpha_init"),  # a SAC field
        ("algo=ddpg algo.num_qvalue_nets=3", "algo.num_qvalue_nets"),  # DDPG has one critic
        ("+algo.exploration_noise=0.3", "algo.exploration_noise"),  # SAC explores by sampling
        ("algo", "algo"),  # no value
        ("loss=torchrl.objectives:TD3Loss", "loss"),  # a deterministic loss, SAC's stochastic actor
        ("+loss_kwargs.loss_function=l2", "loss_kwargs"),  # without loss=
        ("loss=torchrl.objectives:SACLoss +loss_kwargs.loss_functoin=l2", "loss_kwargs.loss_functoin"),
        ("env=HalfCheetah-v3", "env"),  # moved out of gymnasium: an ImportError when made
        ("loss=torchrl.objectives:DQNLoss", "loss"),  # a loss for another kind of networks
        ("algo=td3 algo.policy_noise=-0.2", "algo"),  # the loss's own check of its settings
        ("cuda_graphs=true", "cuda_graphs"),  # without compile=true
        ("cuda_graphs=true compile=true device=cpu", "cuda_graphs"),
        ("device=cuda:x", "device"),
        ("device=cuda:99", "device"),  # with CUDA or without
        ("collector.workers=100 collector.start_method=spawn", "collector.workers"),
        ("collector.start_method=fork", "collector.start_method"),  # a fork of the learner would inherit its threads  # more than can start within batch_timeout_s
        ("replay.n_step=0", "replay.n_step"),
        ("replay.alpha=-0.5", "replay.alpha"),
        ("replay.beta=1.5", "replay.beta"),
        ("replay.eps=0", "replay.eps"),
        ("algo=td3 loss=plugin_losses:SilentTD3 replay.prioritized=true", "replay.prioritized"),  # no td_error
    ],
)
def test_bad_input_is_one_line_naming_the_field(override, field, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default run_dir is under the working directory
    assert main(["train", *override.split()]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert field in err
    assert not children()
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir()), "no run folder is left"


@pytest.mark.parametrize("env_id", ["NoSuchEnv-v0", pytest.param("HalfCheetah-v3", marks=pytest.mark.slow)])
def test_bad_input_exit_code_from_the_shell(env_id, tmp_path):
    """From the shell, with no pytest capturing warnings: gymnasium warned that HalfCheetah-v3
    is out of date (two lines) before it failed to make it."""
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "train", f"env={env_id}", f"run_dir={tmp_path}/r"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert env_id in proc.stderr
    assert not (tmp_path / "r").exists(), "nothing may start before the input is validated"


def test_help_documents_every_required_name(capsys):
    assert main(["train", "--help"]) == 0
    out = capsys.readouterr().out
    for name in ("algo.", "env", "seed", "total_frames", "collector.workers", "run_dir", "utd_ratio", "loss"):
        assert name in out


def scalars(run_dir: Path) -> set[str]:
    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    return set(acc.Tags()["scalars"])


@pytest.mark.parametrize(
    "algo, sync, total, extra",
    # Checkpoints every batch: each one reads the buffer's count, and the updates it owes still run.
    [("sac", False, 1200, ["checkpoint_every=200"]), ("td3", True, 1200, []),
     # Workers claim whole batches: 1100 (not a multiple of 200) once admitted none past 1000 and hung.
     ("ddpg", False, 1100, ["algo.ou_noise=true", "collector.envs_per_worker=2", "threads=1"])],
)
def test_short_training_runs_updates_and_writes_everything(tmp_path, algo, sync, total, extra):
    threads = torch.get_num_threads()
    summary = run(tmp_path, f"algo={algo}", f"collector.sync={str(sync).lower()}", f"total_frames={total}", "eval_every=600", *extra)
    run_dir = Path(summary["run_dir"])
    assert SUMMARY_KEYS <= set(json.loads((run_dir / "summary.json").read_text()))
    assert summary["exit_code"] == 0 and summary["worker_restarts"] == 0
    assert total <= summary["frames"] <= 1200, "the gate stops the workers at total_frames, in whole batches"
    assert summary["updates"] == summary["frames"] - 400, "UTD 1 from init_random_frames on, to the last frame"
    assert abs(summary["utd_ratio"] - 1.0) < 0.35, summary["utd_ratio"]
    assert summary["updates_per_s_learning"] > summary["updates_per_s"], "the same updates in less time: no start-up"
    assert summary["updates_per_s_steady"] > 0 and summary["env_frames_per_s_steady"] > 0, "both quarter marks passed"
    assert summary["buffer_size"] == summary["frames"]
    assert summary["policy_version"] >= 7
    # TorchRL's collector sets the learner to cores − workers threads; ours keeps them, or takes `threads`.
    assert summary["learner_threads"] == (1 if "threads=1" in extra else threads)
    assert torch.get_num_threads() == threads, "the run gives the threads back"
    tags = scalars(run_dir)
    critic = "train/loss_value" if algo == "ddpg" else "train/loss_qvalue"  # TorchRL's names
    assert {critic, "train/loss_actor", "eval/return_mean", "perf/updates_per_s",
            "perf/env_frames_per_s", "perf/utd_ratio", "train/policy_lag", "train/buffer_size",
            "train/episode_return"} <= tags
    if algo == "sac":
        assert {"train/alpha", "train/entropy", "train/loss_alpha", "train/q_value"} <= tags
    assert (run_dir / "config.yaml").exists()
    assert Checkpointer(run_dir / "checkpoints").latest() is not None
    assert not children()


def test_resume_restores_counters_and_buffer(tmp_path):
    first = run(tmp_path, "total_frames=600", "eval_every=10000", "collector.sync=true")
    run_dir = Path(first["run_dir"])
    saved = load_state(Checkpointer(run_dir / "checkpoints").latest())
    assert saved["progress"]["frames"] == first["frames"] == first["buffer_size"]
    assert saved["learner"]["updates"] == first["updates"]
    assert main(["train", f"resume={run_dir}", "total_frames=1000"]) == 0
    second = json.loads((run_dir / "summary.json").read_text())
    assert second["frames"] >= 1000
    assert second["buffer_size"] == second["frames"], "the resumed buffer must hold the old data"
    assert second["updates"] > first["updates"]
    assert second["policy_version"] > first["policy_version"]


@pytest.mark.slow  # the damaged-checkpoint resume is also in test_run_folder.py
def test_resume_skips_a_damaged_checkpoint_and_a_failed_resume_changes_nothing(tmp_path, caplog, capsys):
    first = run(tmp_path, "total_frames=1200", "checkpoint_every=200", "eval_every=10000")
    run_dir = Path(first["run_dir"])
    older, latest = Checkpointer(run_dir / "checkpoints").complete()  # the last two kept
    state = latest / "state.pt"
    state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])  # a disk error, a copy cut short
    assert main(["eval", str(run_dir), "--episodes", "1"]) == 0
    assert main(["train", f"resume={run_dir}", "total_frames=1600"]) == 0
    assert f"checkpoint {latest} is damaged (state.pt has" in caplog.text
    assert json.loads((run_dir / "summary.json").read_text())["frames"] >= 1600
    # No checkpoint left that loads: one line, and the run folder as it was.
    for path in Checkpointer(run_dir / "checkpoints").complete():
        (path / "state.pt").write_bytes(b"")
    config, buffer = (run_dir / "config.yaml").read_text(), sorted((run_dir / "buffer").rglob("*"))
    capsys.readouterr()
    assert main(["train", f"resume={run_dir}", "total_frames=5000"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "resume: no checkpoint under" in err and "verifies" in err, err
    assert (run_dir / "config.yaml").read_text() == config and sorted((run_dir / "buffer").rglob("*")) == buffer


def test_run_dir_that_cannot_be_written_or_is_in_use_is_one_line(tmp_path, capsys):
    (tmp_path / "a_file").write_text("")
    assert main(["train", f"run_dir={tmp_path / 'a_file' / 'run'}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "run_dir: cannot write to" in err, err
    run_dir = tmp_path / "busy"
    run_dir.mkdir()
    with open(run_dir / ".lock", "a") as held:  # as a training in progress holds it
        fcntl.flock(held, fcntl.LOCK_EX)
        assert main(["train", f"run_dir={run_dir}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is in use by another training" in err, err
    assert not (run_dir / "config.yaml").exists()


def test_torchrl_sacloss_trains_through_the_plugin_path(tmp_path):
    summary = run(
        tmp_path, "loss=torchrl.objectives:SACLoss", "+loss_kwargs.loss_function=l2", "total_frames=600", "eval_every=10000"
    )
    assert summary["loss"] == "torchrl.objectives:SACLoss"
    assert summary["updates"] >= 200
    assert {"train/loss_actor", "train/loss_qvalue", "train/loss_alpha"} <= scalars(Path(summary["run_dir"]))


@pytest.mark.parametrize("loss", [pytest.param(name, marks=pytest.mark.slow) for name in ("CrossQLoss", "IQLLoss", "REDQLoss")])
def test_more_torchrl_losses_train_and_evaluate_from_their_checkpoint(tmp_path, loss):
    """CrossQ keeps no target networks (nothing to soft-update); IQL needs V(s), which is built;
    REDQ registers a buffer at its first forward, which its checkpoint holds."""
    summary = run(tmp_path, f"loss=torchrl.objectives:{loss}", "total_frames=1000", "eval_every=10000")
    assert summary["exit_code"] == 0 and summary["updates"] >= 500, summary
    assert main(["eval", summary["run_dir"], "--episodes", "1"]) == 0


def test_a_plugin_loss_failing_on_the_first_batch_is_one_line(tmp_path, capsys):
    """TQC needs a critic with quantile outputs; its error names it, the workers are gone."""
    assert main(["train", *FAST, "loss=torchrl.objectives:TQCLoss", "total_frames=1000", f"run_dir={tmp_path / 'run'}"]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("offpolicy: error: loss: TQCLoss failed on the first batch"), last
    assert not children()


def test_readme_custom_loss_example_trains(tmp_path, monkeypatch):
    """The README's worked example, taken from the README itself."""
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    source = readme.split("# my_losses.py\n", 1)[1].split("```", 1)[0]
    (tmp_path / "my_losses.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    summary = run(tmp_path, "loss=my_losses:FloorSAC", "total_frames=600", "eval_every=10000")
    assert summary["updates"] >= 200
    assert {"train/loss_actor", "train/loss_qvalue"} <= scalars(Path(summary["run_dir"]))


def test_eval_command_prints_mean_and_std(tmp_path, capsys):
    summary = run(tmp_path, "total_frames=600", "eval_every=10000")
    assert main(["eval", summary["run_dir"], "--episodes", "2"]) == 0
    assert "±" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["eval", summary["run_dir"], "--episodes", "0"])
    assert "--episodes: must be >= 1" in capsys.readouterr().err
    # A new training into the folder would mix two runs' checkpoints: refused, nothing touched.
    config = (Path(summary["run_dir"]) / "config.yaml").read_text()
    assert main(["train", f"run_dir={summary['run_dir']}", "seed=7"]) == 2
    assert "holds a run already" in capsys.readouterr().err
    assert (Path(summary["run_dir"]) / "config.yaml").read_text() == config
    # A run trained on a GPU evaluates on the CPU, on a machine with no GPU too.
    saved = Path(summary["run_dir"]) / "config.yaml"
    saved.write_text(saved.read_text().replace("device: auto", "device: cuda"))
    assert main(["eval", summary["run_dir"], "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "over 1 episode: " in out and "nan" not in out, out


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg"])
@pytest.mark.parametrize("sync", [False, True])
def test_return_improves_over_random_policy(tmp_path, algo, sync):
    """A uniform random policy scores about −1200 on Pendulum-v1."""
    summary = run(
        tmp_path, f"algo={algo}", f"collector.sync={str(sync).lower()}", "algo.width=128",
        "total_frames=8000", "init_random_frames=1000", "eval_every=4000", "eval_episodes=5",
    )
    assert summary["eval_return_mean"] > -800, summary


@pytest.mark.slow
def test_sac_learns_pendulum_quickly(tmp_path):
    """The default suite's learning check: a uniform random policy scores about −1200."""
    summary = run(tmp_path, "algo.width=128", "total_frames=6000", "init_random_frames=1000", "eval_every=6000", "eval_episodes=5")
    assert summary["eval_return_mean"] > -900, summary
