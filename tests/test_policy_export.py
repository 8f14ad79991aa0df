"""A trained policy out of its run folder: ``load_policy`` acts as the learner's actor, the
exported ONNX and ``torch.export`` programs act as it does, ``eval`` reproduces a run's own
figure, and the videos have the episodes' frames."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from collectors.envs import Render, inspect_env, make_env
from helpers import FAST, children, run
from pipeline import evaluate, export_policy, load_policy, train
from pipeline.builder import make_learner, make_loss
from pipeline.checkpoint import Checkpointer, load_state
from pipeline.cli import main
from pipeline.config import compose
from pipeline.config import ConfigError
from pipeline.policy import RunError


class Runs(dict):
    """A short finished run per algo on Pendulum-v1, past its first updates, evaluated at the end
    (with its tensorboard video), trained on first use through the Python API with a dict of
    overrides."""

    def __init__(self, root: Path):
        super().__init__()
        self.root = root

    def __missing__(self, algo: str) -> Path:
        summary = train({**dict(o.split("=", 1) for o in FAST), "algo": algo, "run_dir": str(self.root / algo),
                         "total_frames": 1000, "collector": {"workers": 1}, "eval_every": 100000, "eval_episodes": 4,
                         "logger": {"video": True}})
        assert summary["exit_code"] == 0 and summary["updates"] > 300, summary
        self[algo] = Path(summary["run_dir"])
        return self[algo]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Runs:
    return Runs(tmp_path_factory.mktemp("policies"))


def test_the_python_api_refuses_as_the_command_line_does(tmp_path):
    with pytest.raises(ConfigError, match="algo.lr"):
        train({"algo": {"lr": -1.0}, "run_dir": str(tmp_path / "r")})
    with pytest.raises(ConfigError, match="nosuch"):
        train(["nosuch=1"])
    with pytest.raises(ConfigError, match="env: unknown gymnasium id 'NoSuchEnv-v0'"):
        train({"env": "NoSuchEnv-v0"})
    with pytest.raises(RunError, match="does not exist"):
        evaluate(tmp_path / "nowhere")
    assert not list(tmp_path.iterdir())


def _held_out(env_id: str, n: int = 500) -> np.ndarray:
    """Observations the buffer does not hold: a random-action rollout of other seeds."""
    env = make_env(env_id)
    env.set_seed(4242)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(4242)
        obs = env.rollout(n, break_when_any_done=False).get("observation")
    env.close()
    return obs.numpy()


def _learners_actor(run_dir: Path):
    """The actor of the checkpoint's learner, built and loaded here without ``load_run``."""
    cfg = compose(["device=cpu", "compile=false"], base=run_dir / "config.yaml")
    learner = make_learner(cfg, make_loss(cfg, inspect_env(cfg.env)))
    learner.load_state_dict(load_state(Checkpointer(run_dir / "checkpoints").latest())["learner"])
    return learner.loss.actor_network


def test_load_policy_acts_as_the_learners_actor_bit_for_bit(runs):
    policy = load_policy(runs["sac"])
    obs = _held_out("Pendulum-v1")
    actor = _learners_actor(runs["sac"])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        expected = actor(TensorDict(observation=torch.from_numpy(obs), batch_size=[len(obs)])).get("action")
    actions = policy(obs)
    assert isinstance(actions, np.ndarray) and actions.dtype == np.float32 and actions.shape == (len(obs), 1)
    assert torch.equal(torch.from_numpy(actions), expected)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):  # one observation, any float dtype
        one = actor(TensorDict(observation=torch.from_numpy(obs[3]), batch_size=[])).get("action")
    assert torch.equal(torch.from_numpy(policy(obs[3].astype(np.float64))), one)
    assert (actions >= policy.action_low).all() and (actions <= policy.action_high).all()
    assert policy.module.spec["action"].space.high.item() == 2.0  # the TorchRL module, with its spec
    with pytest.raises(ValueError, match=r"takes \(3,\)"):
        policy(np.zeros(4))


def test_a_run_with_log_sigma_bounds_trains_and_its_policy_leaves_with_them(tmp_path):
    """The bounds reach the saved config, the checkpoint's actor and ``load_policy``'s module; the
    deterministic policy (tanh of μ, no σ) acts as the learner's and exports."""
    from losses.networks import ClampedLogSigma

    summary = train({**dict(o.split("=", 1) for o in FAST), "run_dir": str(tmp_path / "run"), "total_frames": 1000,
                     "collector": {"workers": 1}, "eval_every": 100000, "algo": {"log_sigma_bounds": [-5, 1]}})
    assert summary["exit_code"] == 0 and summary["updates"] > 300, summary
    run_dir = Path(summary["run_dir"])
    actor = _learners_actor(run_dir)
    scale = actor.module[0].module[-1]
    assert isinstance(scale, ClampedLogSigma) and (scale.low, scale.high) == (-5.0, 1.0)
    obs = _held_out("Pendulum-v1")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        expected = actor(TensorDict(observation=torch.from_numpy(obs), batch_size=[len(obs)])).get("action")
    policy = load_policy(run_dir)
    assert isinstance(policy.module.module[0].module[-1], ClampedLogSigma)
    assert torch.equal(torch.from_numpy(policy(obs)), expected)
    meta = export_policy(run_dir, "pt2", tmp_path / "p.pt2")
    assert meta["check"]["max_abs_diff"] <= 1e-5


def test_load_policy_works_in_a_fresh_interpreter_elsewhere(runs, tmp_path):
    """Only the installed package, from another directory, numpy in and numpy out."""
    obs = _held_out("Pendulum-v1", 20)
    np.save(tmp_path / "obs.npy", obs)
    script = (f"import numpy as np, json; from pipeline import load_policy; p = load_policy({str(runs['sac'])!r}); "
              f"print(json.dumps(p(np.load('obs.npy')).tolist()))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert np.array_equal(np.array(json.loads(out.stdout.splitlines()[-1]), dtype=np.float32), load_policy(runs["sac"])(obs))


@pytest.mark.parametrize("algo", ["sac", pytest.param("td3", marks=pytest.mark.slow), pytest.param("ddpg", marks=pytest.mark.slow)])
def test_the_onnx_program_acts_as_the_actor(runs, tmp_path, algo):
    import onnxruntime

    out = tmp_path / f"{algo}.onnx"
    meta = export_policy(runs[algo], "onnx", out)
    assert meta["check"]["observations"] == 1000 and meta["check"]["from"] == "replay buffer"
    assert meta["check"]["max_abs_diff"] <= 1e-5
    sidecar = json.loads(out.with_name(out.name + ".json").read_text())
    assert sidecar == meta and sidecar["input"]["shape"] == ["batch", 3] and sidecar["output"]["low"] == [-2.0]
    import hashlib

    assert sidecar["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    obs = _held_out("Pendulum-v1")
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    (actions,) = session.run(["action"], {"observation": obs})
    assert np.abs(actions - load_policy(runs[algo])(obs)).max() <= 1e-5
    (one,) = session.run(["action"], {"observation": obs[:1]})  # any batch size
    assert one.shape == (1, 1)


def test_the_pt2_program_reloads_with_torch_export(runs, tmp_path):
    out = tmp_path / "sac.pt2"
    assert main(["export", str(runs["sac"]), "--format", "pt2", "--out", str(out)]) == 0
    obs = _held_out("Pendulum-v1")
    program = torch.export.load(out).module()
    with torch.no_grad():
        actions = program(torch.from_numpy(obs))
    assert (actions - torch.from_numpy(load_policy(runs["sac"])(obs))).abs().max() <= 1e-5


def test_export_refuses_in_one_line(runs, tmp_path, capsys, monkeypatch):
    def refused(*args) -> str:
        try:
            code = main(["export", *args])
        except SystemExit as exit:  # argparse's own refusal
            code = exit.code
        assert code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        return err

    out = tmp_path / "p.onnx"
    assert "invalid choice: 'tflite'" in refused(str(runs["sac"]), "--format", "tflite")
    assert "is not a run folder" in refused(str(tmp_path), "--format", "onnx")
    out.write_text("mine")
    assert "exists (--force replaces it)" in refused(str(runs["sac"]), "--format", "onnx", "--out", str(out))
    assert out.read_text() == "mine"
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else find_spec(name, *a))
    assert "needs onnxruntime: pip install 'offpolicy[export]'" in refused(str(runs["sac"]), "--format", "onnx", "--force",
                                                                           "--out", str(out))


def test_a_program_that_does_not_agree_is_not_written(runs, tmp_path):
    out = tmp_path / "p.onnx"
    with pytest.raises(RunError, match="differs from the checkpoint's actor by .* tolerance -1"):
        export_policy(runs["sac"], "onnx", out, tolerance=-1.0)  # no difference passes
    assert not list(tmp_path.iterdir())


def test_eval_gives_the_runs_own_last_figure_to_the_digit(runs, capsys):
    summary = json.loads((runs["sac"] / "summary.json").read_text())
    assert main(["eval", str(runs["sac"])]) == 0
    out = capsys.readouterr().out
    assert f"over 4 episodes: {summary['eval_return_mean']:.2f} ± {summary['eval_return_std']:.2f}" in out, out
    assert f"the run's own evaluation of this checkpoint: {summary['eval_return_mean']:.2f}" in out
    other = evaluate(runs["sac"], seed=12345)
    assert other.run_eval_return is None and other.returns != evaluate(runs["sac"]).returns
    assert other.stderr == pytest.approx(np.std(other.returns, ddof=1) / 2)


def test_a_pendulum_video_has_an_episodes_frames(runs, tmp_path, capsys):
    import imageio.v2 as imageio

    video = tmp_path / "pendulum.mp4"
    assert main(["eval", str(runs["sac"]), "--episodes", "2", "--video", str(video), "--video-episodes", "2"]) == 0
    assert f"video: {video}" in capsys.readouterr().out
    for path in (video, tmp_path / "pendulum-2.mp4"):
        with imageio.get_reader(path) as reader:
            assert reader.count_frames() == 200 and reader.get_meta_data()["size"] == (500, 500)
    assert main(["eval", str(runs["sac"]), "--video", str(video)]) == 2
    assert "exists (--force replaces it)" in capsys.readouterr().err
    assert not children()  # no encoder left running


def _mujoco_renders() -> str:
    from pipeline.video import VideoError, check_renders

    try:
        check_renders("HalfCheetah-v5", (64, 48))
    except VideoError as err:
        return str(err)
    return ""


def test_a_mujoco_episode_is_rendered_offscreen(tmp_path):
    """HalfCheetah-v5 through EGL (or whatever MUJOCO_GL names): 30 steps, 30 frames of 64 × 48."""
    import imageio.v2 as imageio

    from pipeline.evaluation import evaluate as episodes
    from pipeline.video import episode_videos, write_mp4

    why = _mujoco_renders()
    if why:
        pytest.skip(why)
    env = make_env("HalfCheetah-v5", 2, render=Render((64, 48)))
    policy = lambda td: td.set("action", torch.zeros(*td.batch_size, 6))  # noqa: E731
    result = episodes(policy, env, 30, seed=0, record=1)
    env.close()
    (frames,) = episode_videos(result)
    assert len(frames) == 30 and frames[0].shape == (48, 64, 3) and result.fps == pytest.approx(20.0)
    write_mp4(tmp_path / "cheetah.mp4", frames, result.fps)
    with imageio.get_reader(tmp_path / "cheetah.mp4") as reader:  # its ffmpeg process ends with it
        assert reader.count_frames() == 30 and reader.get_meta_data()["size"] == (64, 48)
    assert not children()


def test_what_cannot_make_a_video_is_one_line(runs, tmp_path, capsys, monkeypatch):
    import gymnasium as gym

    from pipeline.video import VideoError, check_renders

    gym.register("NoFrames-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv", max_episode_steps=20,
                 kwargs={}, disable_env_checker=True)
    monkeypatch.setattr(gym.envs.classic_control.PendulumEnv, "metadata", {"render_modes": ["human"], "render_fps": 30})
    with pytest.raises(VideoError, match="'NoFrames-v0' has no rgb_array render mode"):
        check_renders("NoFrames-v0")
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "imageio_ffmpeg" else find_spec(name, *a))
    assert main(["eval", str(runs["sac"]), "--video", str(tmp_path / "v.mp4")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "imageio_ffmpeg is missing" in err and "offpolicy[video]" in err, err


def test_tensorboard_gets_an_evaluation_video(runs):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(runs["sac"] / "tb"), size_guidance={"images": 0})
    events.Reload()
    (video,) = events.Images("eval/video")  # tensorboard keeps a video as an animated GIF image
    assert (video.width, video.height) == (160, 160) and video.encoded_image_string[:6] == b"GIF89a"
    assert not children()


@pytest.mark.slow  # a 1,000-step episode rendered in software: minutes
def test_a_halfcheetah_video_from_the_command_line(tmp_path, capsys):
    import imageio.v2 as imageio

    why = _mujoco_renders()
    if why:
        pytest.skip(why)
    summary = run(tmp_path, "env=HalfCheetah-v5", "total_frames=600", "collector.workers=1", "eval_every=600")
    video = tmp_path / "cheetah.mp4"
    assert main(["eval", summary["run_dir"], "--episodes", "1", "--video", str(video)]) == 0, capsys.readouterr().err
    with imageio.get_reader(video) as reader:
        assert reader.count_frames() == 1000 and reader.get_meta_data()["size"] == (480, 480)
    assert not children()
