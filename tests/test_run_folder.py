"""Run folders are untrusted input: crafted files never run, damaged checkpoints fall back, a
signal stop resumes cleanly, and what a run writes is strict JSON."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import signal
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from helpers import children, finish, launch, run, stderr_of, wait_for_claims
from collectors.replay import make_replay_buffer
from pipeline.checkpoint import MANIFEST, Checkpointer, UnsafeCheckpoint, restore_buffer
from pipeline.cli import main
from pipeline.config import ConfigError
from pipeline.policy import RunError, load_policy

MARKER_NAME = "pwned"
#: Everything that reads a run folder: each refuses a crafted one alike.
READERS = ["eval", "export", "load_policy", "resume"]


def _attempt(command: str, run_dir: Path, capsys, *extra: str) -> tuple[int, str]:
    """``command`` on ``run_dir`` (``extra``: the modules vouched for): its exit code and stderr,
    or for the Python API's ``load_policy``, 2 and the message of the error it raises."""
    if command == "load_policy":
        try:
            load_policy(run_dir, imports=extra)
        except (RunError, ConfigError) as err:
            return 2, str(err)
        return 0, ""
    args = {"eval": ["eval", str(run_dir), "--episodes", "1"],
            "export": ["export", str(run_dir), "--format", "pt2", "--out", str(run_dir.parent / "exported.pt2")],
            "resume": ["train", f"resume={run_dir}", "total_frames=1600"]}[command]
    code = main([*args, *extra])
    return code, capsys.readouterr().err.strip()


class _Payload:
    """Unpickling this creates a file: what a crafted run folder would do to whoever opens it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _strict(text: str):
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def _rewrite_manifest(checkpoint: Path, name: str) -> None:
    """Make the manifest agree with a replaced file, as a deliberate tamperer would."""
    manifest = json.loads((checkpoint / MANIFEST).read_text())
    data = (checkpoint / name).read_bytes()
    manifest["files"][name] = {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (checkpoint / MANIFEST).write_text(json.dumps(manifest))


def _tree(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished run with two checkpoints (the last two of several)."""
    root = tmp_path_factory.mktemp("trained")
    summary = run(root, "total_frames=1200", "checkpoint_every=400", "eval_every=100000", "collector.sync=true")
    assert summary["exit_code"] == 0
    return Path(summary["run_dir"])


@pytest.fixture
def run_dir(trained, tmp_path) -> Path:
    copy = tmp_path / "run"
    shutil.copytree(trained, copy)
    return copy


def test_the_stdout_line_is_strict_json(monkeypatch, capsys):
    """A figure never measured (a run stopped before its first evaluation) prints as null."""
    import pipeline.training

    summary = {"frames": 10, "updates": 0, "wall_time_s": 1.0, "eval_return_mean": float("nan"), "run_dir": "r",
               "checkpoint": "c", "error": "", "stopped_by": "SIGTERM", "exit_code": 143}
    monkeypatch.setattr(pipeline.training, "train", lambda cfg: summary)
    assert main(["train", "total_frames=2000"]) == 143
    out = capsys.readouterr().out.splitlines()
    assert _strict(out[0]) == {"frames": 10, "updates": 0, "wall_time_s": 1.0, "eval_return_mean": None}


@pytest.mark.parametrize("command", READERS)
def test_a_crafted_state_never_runs(run_dir, tmp_path, capsys, command):
    marker = tmp_path / MARKER_NAME
    for checkpoint in Checkpointer(run_dir / "checkpoints").complete():
        torch.save({"learner": _Payload(marker), "progress": {}, "rng": {}}, checkpoint / "state.pt")
        _rewrite_manifest(checkpoint, "state.pt")
    before = _tree(run_dir)
    code, err = _attempt(command, run_dir, capsys)
    assert code == 2
    assert len(err.splitlines()) == 1 and "state.pt holds more than tensors" in err and "refused" in err, err
    assert not marker.exists()
    assert _tree(run_dir) == before


@pytest.mark.parametrize("part, value", [("progress", {"frames": "many"}), ("progress", {"shell": 1}),
                                         ("learner", {"loss": 3}), ("rng", {"torch": "seed"})])
@pytest.mark.parametrize("command", READERS)
def test_a_forged_state_of_plain_values_is_one_line(run_dir, capsys, command, part, value):
    """Tensors and plain values in the wrong places, with a manifest rewritten to match."""
    for checkpoint in Checkpointer(run_dir / "checkpoints").complete():
        state = torch.load(checkpoint / "state.pt", weights_only=True)
        torch.save({**state, part: value}, checkpoint / "state.pt")
        _rewrite_manifest(checkpoint, "state.pt")
    code, err = _attempt(command, run_dir, capsys)
    # a generator's state is checked as the file is verified: the checkpoint counts as damaged
    said = "verifies" if part == "rng" else "not of the form offpolicy writes"
    assert code == 2 and len(err.splitlines()) == 1 and said in err, err


@pytest.mark.parametrize("key", ["loss", "env"])
@pytest.mark.parametrize("command", READERS)
def test_a_module_shipped_with_the_run_folder_is_imported_only_when_vouched_for(
    run_dir, tmp_path, capsys, monkeypatch, command, key
):
    """A config.yaml naming a module that lies beside it (on the path, as the working directory
    is) never makes eval or resume run it; naming it on the command line does."""
    marker, module = tmp_path / MARKER_NAME, f"planted_{command}_{key}"  # a module is imported once a process
    (run_dir / f"{module}.py").write_text(f"import pathlib\npathlib.Path({str(marker)!r}).touch()\n")
    monkeypatch.syspath_prepend(str(run_dir))
    value = f"{module}:PlantedLoss" if key == "loss" else f"{module}:Pendulum-v1"
    saved = run_dir / "config.yaml"
    line = "loss: ''" if key == "loss" else "env: Pendulum-v1"
    assert line in saved.read_text()
    saved.write_text(saved.read_text().replace(line, f"{key}: {value}"))
    before = _tree(run_dir)
    code, err = _attempt(command, run_dir, capsys)
    assert code == 2 and len(err.splitlines()) == 1 and f"give {key}={value} to import it" in err, err
    assert not marker.exists()
    assert _tree(run_dir) == before
    _attempt(command, run_dir, capsys, f"{key}={value}")  # vouched for: imported (a module of no loss, of no env: refused next)
    assert marker.exists()


def test_an_installed_loss_module_named_by_the_run_evaluates(run_dir, capsys):
    """TorchRL's losses are an installed package: a run that trained one evaluates as it is."""
    saved = run_dir / "config.yaml"
    saved.write_text(saved.read_text().replace("loss: ''", "loss: torchrl.objectives:SACLoss"))
    assert main(["eval", str(run_dir), "--episodes", "1"]) == 0, capsys.readouterr().err


def test_a_resume_refused_on_a_setting_keeps_the_runs_config(run_dir, capsys):
    config = (run_dir / "config.yaml").read_text()
    assert main(["train", f"resume={run_dir}", "total_frames=1600", "algo.width=32"]) == 2
    assert "other network sizes" in capsys.readouterr().err
    assert (run_dir / "config.yaml").read_text() == config
    assert main(["eval", str(run_dir), "--episodes", "1"]) == 0


@pytest.mark.parametrize("command", READERS)
def test_a_garbled_config_or_a_missing_env_is_one_line(run_dir, capsys, command):
    code, err = _attempt(command, run_dir, capsys, "env=NoSuchEnv-v0")
    assert code == 2 and len(err.splitlines()) == 1 and "NoSuchEnv-v0" in err, err
    (run_dir / "config.yaml").write_text("env: [")
    code, err = _attempt(command, run_dir, capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "config.yaml' does not read" in err, err


def test_a_run_trained_on_ray_evaluates_where_ray_is_absent(run_dir, capsys, monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else find_spec(name, *a))
    saved = run_dir / "config.yaml"
    saved.write_text(saved.read_text().replace("backend: process", "backend: ray"))
    assert main(["eval", str(run_dir), "--episodes", "1"]) == 0, capsys.readouterr().err


def test_a_new_run_never_writes_over_a_folder_that_is_not_a_run(tmp_path, capsys):
    folder = tmp_path / "data"
    (folder / "buffer").mkdir(parents=True)
    (folder / "buffer" / "frames.npy").write_bytes(b"1234")
    (folder / "notes.txt").write_text("mine")
    before = _tree(folder)
    assert main(["train", "total_frames=2000", f"run_dir={folder}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds 'notes.txt', which is not a run's" in err, err
    assert _tree(folder) == before


@pytest.mark.parametrize("command", READERS)
def test_a_pickle_dropped_into_the_buffer_folder_is_refused(run_dir, tmp_path, capsys, command):
    """TorchRL's ``rb.loads`` would unpickle ``prefetch.pkl``; a file offpolicy does not write
    refuses the whole folder, even where the checkpoint before is intact."""
    marker = tmp_path / MARKER_NAME
    latest = Checkpointer(run_dir / "checkpoints").latest()
    torch.save(_Payload(marker), latest / "buffer" / "prefetch.pkl")
    code, err = _attempt(command, run_dir, capsys)
    assert code == 2
    assert len(err.splitlines()) == 1 and "buffer/prefetch.pkl" in err and "refused" in err, err
    assert not marker.exists()


def _small_buffer(tmp_path: Path, frames: int):
    replay_buffer = make_replay_buffer(100, 8, tmp_path / "scratch")
    rows = TensorDict({
        "observation": torch.randn(frames, 3),
        "action": torch.rand(frames, 1),
        ("next", "observation"): torch.randn(frames, 3),
        ("next", "reward"): torch.randn(frames, 1),
        ("next", "done"): torch.rand(frames, 1) > 0.9,
        ("collector", "traj_ids"): torch.arange(frames),
    }, [frames])
    replay_buffer.extend(rows)
    return replay_buffer


def _state(updates: int) -> dict:
    return {"learner": {"updates": updates, "w": torch.randn(4)}, "progress": {"frames": updates}}


def _damage(file: Path, how: str) -> None:
    data = file.read_bytes()
    if how == "truncate":
        file.write_bytes(data[: len(data) // 2])
    elif how == "garble":
        middle = len(data) // 2
        file.write_bytes(data[:middle] + bytes([data[middle] ^ 0xFF]) + data[middle + 1:])
    else:
        file.unlink()


FILES = ["state.pt", "buffer/buffer.json", "MANIFEST.json", *[f"buffer/leaf-{i}.bin" for i in range(6)]]


@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("how", ["truncate", "garble", "delete"])
def test_each_damaged_file_falls_back_to_the_previous_checkpoint(tmp_path, caplog, name, how):
    checkpointer = Checkpointer(tmp_path / "checkpoints")
    first = _small_buffer(tmp_path / "a", 40)
    older = checkpointer.save(40, _state(10), first)
    second = _small_buffer(tmp_path / "b", 70)
    latest = checkpointer.save(70, _state(20), second)
    _damage(latest / name, how)
    with caplog.at_level(logging.WARNING):
        checkpoint = checkpointer.load_latest()
    assert checkpoint.path == older and checkpoint.state["learner"]["updates"] == 10
    [warning] = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert str(latest) in warning and name in warning
    restored = make_replay_buffer(100, 8, tmp_path / "restored")
    restore_buffer(checkpoint, restored)
    assert len(restored) == 40 and restored.write_count == 40
    assert (restored.storage[torch.arange(40)] == first.storage[torch.arange(40)]).all()
    # The one before damaged too: nothing verifies, and the caller says so in one line.
    _damage(older / name, how)
    with pytest.raises(FileNotFoundError, match="verifies"):
        checkpointer.load_latest()


def test_a_restored_buffer_goes_on_where_the_saved_one_would(tmp_path):
    """Past a wrap-around: the write cursor and count come back, not just the rows."""
    checkpointer = Checkpointer(tmp_path / "checkpoints")
    saved = _small_buffer(tmp_path / "a", 130)  # 100 slots: 30 overwritten
    path = checkpointer.save(130, _state(1), saved)
    restored = make_replay_buffer(100, 8, tmp_path / "restored")
    restore_buffer(checkpointer.load_latest(), restored)
    assert len(restored) == 100 and restored.write_count == 130 and restored._writer._cursor == 30
    more = _small_buffer(tmp_path / "c", 5).storage[torch.arange(5)]
    saved.extend(more)
    restored.extend(more)
    assert (restored.storage[torch.arange(100)] == saved.storage[torch.arange(100)]).all()
    assert path.name == "step-000000000130"


def test_a_manifest_naming_a_foreign_file_is_refused(tmp_path):
    checkpointer = Checkpointer(tmp_path / "checkpoints")
    latest = checkpointer.save(40, _state(1), _small_buffer(tmp_path / "a", 40))
    (latest / "buffer" / "prefetch.pkl").write_bytes(b"\x80\x04N.")
    _rewrite_manifest(latest, "buffer/prefetch.pkl")
    with pytest.raises(UnsafeCheckpoint, match="prefetch.pkl"):
        checkpointer.load_latest()


def test_resume_from_a_damaged_checkpoint_trains_on_the_previous_buffer(run_dir, caplog, capsys):
    older, latest = Checkpointer(run_dir / "checkpoints").complete()
    meta = json.loads((older / "buffer" / "buffer.json").read_text())
    leaf = next(leaf for leaf in meta["leaves"] if leaf["key"] == ["observation"])
    observations = (older / leaf["file"]).read_bytes()
    _damage(latest / leaf["file"], "truncate")
    frames = load_frames(older)
    with caplog.at_level(logging.WARNING):
        assert main(["train", f"resume={run_dir}", f"total_frames={frames + 400}"]) == 0
    assert sum(f"checkpoint {latest} is damaged" in r.getMessage() for r in caplog.records) == 1
    summary = _strict((run_dir / "summary.json").read_text())
    assert summary["frames"] == summary["buffer_size"] == frames + 400
    final = Checkpointer(run_dir / "checkpoints").latest()
    final_meta = json.loads((final / "buffer" / "buffer.json").read_text())
    final_leaf = next(leaf for leaf in final_meta["leaves"] if leaf["key"] == ["observation"])
    assert (final / final_leaf["file"]).read_bytes()[: len(observations)] == observations


def load_frames(checkpoint: Path) -> int:
    return json.loads((checkpoint / MANIFEST).read_text())["frames"]


def test_resume_with_every_checkpoint_damaged_is_one_line_and_changes_nothing(run_dir, capsys):
    for checkpoint in Checkpointer(run_dir / "checkpoints").complete():
        _damage(checkpoint / "buffer" / "leaf-0.bin", "garble")
    before = _tree(run_dir)
    assert main(["train", f"resume={run_dir}", "total_frames=5000"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "verifies" in err, err
    assert _tree(run_dir) == before


def test_missing_folders_and_the_checkpoint_eval_used_are_named(run_dir, tmp_path, capsys):
    assert main(["train", f"resume={tmp_path / 'nowhere'}"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["eval", str(run_dir), "--episodes", "1"]) == 0
    assert f"checkpoint {Checkpointer(run_dir / 'checkpoints').latest()} at 1200 frames" in capsys.readouterr().out


@pytest.mark.slow  # the counts across a resume are also in test_pipeline.py, the signals in test_reliability.py
def test_ctrl_c_then_resume_starts_cleanly_with_the_exact_counts(tmp_path):
    """Ctrl-C reaches the whole process group, workers included; the resume then spends no
    restart (before, the learner owed updates the gate waited for, and the workers timed out)."""
    run_dir = tmp_path / "run"
    proc = launch(run_dir, "total_frames=100000", "eval_every=100000")
    try:
        wait_for_claims(run_dir, 1400, proc)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=60) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    stopped = _strict((run_dir / "summary.json").read_text())  # never evaluated: null, not NaN
    assert stopped["stopped_by"] == "SIGINT" and stopped["eval_return_mean"] is None
    assert f"stopped by SIGINT at {stopped['frames']} frames and {stopped['updates']} updates; continue with: " \
           f"offpolicy train resume={run_dir}" in stderr_of(proc)
    state = Checkpointer(run_dir / "checkpoints").load_latest(with_buffer=False).state
    assert state["progress"]["updates"] == state["learner"]["updates"] == stopped["updates"]
    resumed = launch(run_dir, f"resume={run_dir}", f"total_frames={stopped['frames'] + 400}")
    stderr = finish(resumed, 240)
    assert f"at {stopped['frames']} frames, {stopped['updates']} updates" in stderr
    summary = _strict((run_dir / "summary.json").read_text())
    assert summary["worker_restarts"] == 0 and summary["worker_failures"] == [], stderr[-2000:]
    # UTD 1 after the 400 random frames, to the update: none lost, none repeated.
    assert summary["updates"] == summary["frames"] - 400
    assert "last_cursor is None" not in stderr and "ERROR" not in stderr
    assert not children()


@pytest.mark.parametrize("workers, start", [(100, "spawn"), (5000, "forkserver")])
def test_more_workers_than_can_start_in_time_is_one_line_and_leaves_no_folder(tmp_path, capsys, workers, start):
    run_dir = tmp_path / "run"
    assert main(["train", f"collector.workers={workers}", f"collector.start_method={start}", f"run_dir={run_dir}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "collector.workers" in err and "batch_timeout_s" in err, err
    assert not run_dir.exists() and not children()


def test_a_run_that_never_collected_leaves_no_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("FAULT_INIT", "kill")  # every worker, every start
    summary = run(tmp_path, "env=fault_envs:StartupFaultPendulum-v0", "collector.max_worker_restarts=0")
    assert summary["exit_code"] == 1 and summary["frames"] == 0
    assert summary["run_dir"] is None and not (tmp_path / "run").exists()
    assert not children()
