"""Per-env presets: chosen by env id and algorithm, said at start-up, each value overridable."""

from __future__ import annotations

import pytest

from pipeline.cli import main
from pipeline.config import ConfigError, compose, preset_path


def test_an_envs_preset_applies_under_the_command_lines_values():
    cfg = compose(["env=Hopper-v5"])
    assert (cfg.algo.lr, cfg.algo.fixed_alpha, cfg.algo.alpha_init) == (1e-3, True, 0.2)
    assert (cfg.collector.envs_per_worker, cfg.collector.sync, cfg.publish_every) == (1, True, 8)
    assert "preset for Hopper-v5 (configs/presets/sac/Hopper-v5.yaml" in cfg.preset_choice
    given = compose(["env=Hopper-v5", "algo.lr=3e-4", "publish_every=100"])
    assert (given.algo.lr, given.publish_every, given.algo.fixed_alpha) == (3e-4, 100, True)
    assert "algo.lr" not in given.preset_choice and "publish_every" not in given.preset_choice


def test_preset_none_and_other_algorithms_keep_the_algorithms_own_settings():
    cfg = compose(["env=Hopper-v5", "preset=none"])
    assert (cfg.algo.lr, cfg.algo.fixed_alpha, cfg.publish_every, cfg.preset_choice) == (3e-4, False, 100, "")
    assert compose(["env=Hopper-v5", "algo=td3"]).preset_choice == ""
    assert compose(["env=HalfCheetah-v5", "algo=td3"]).preset_choice == ""
    assert compose(["env=Pendulum-v1"]).preset_choice == ""


def test_halfcheetahs_preset_changes_the_settings_and_keeps_the_shape():
    cfg, plain = compose(["env=HalfCheetah-v5"]), compose(["env=HalfCheetah-v5", "preset=none"])
    assert (cfg.algo.lr, cfg.algo.fixed_alpha, cfg.algo.alpha_init) == (1e-3, True, 0.2)
    assert (cfg.collector, cfg.publish_every) == (plain.collector, plain.publish_every)
    assert "preset for HalfCheetah-v5 (configs/presets/sac/HalfCheetah-v5.yaml" in cfg.preset_choice


def test_walker2ds_preset_is_hoppers_settings_and_shape():
    cfg, hopper = compose(["env=Walker2d-v5"]), compose(["env=Hopper-v5"])
    assert (cfg.algo, cfg.collector, cfg.publish_every) == (hopper.algo, hopper.collector, hopper.publish_every)
    assert cfg.algo != compose(["env=Walker2d-v5", "preset=none"]).algo
    assert "preset for Walker2d-v5 (configs/presets/sac/Walker2d-v5.yaml" in cfg.preset_choice


def test_a_resumed_run_keeps_its_saved_values(tmp_path):
    from omegaconf import OmegaConf

    saved = tmp_path / "config.yaml"
    saved.write_text(OmegaConf.to_yaml(OmegaConf.structured(compose(["env=Hopper-v5", "algo.lr=3e-4"]))))
    resumed = compose([], base=saved)
    assert (resumed.preset, resumed.algo.lr, resumed.publish_every, resumed.preset_choice) == ("auto", 3e-4, 8, "")


def test_a_bad_preset_value_or_file_is_one_line(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="preset: 'best' is not supported"):
        compose(["env=Hopper-v5", "preset=best"])
    monkeypatch.setattr("pipeline.config.PRESETS", tmp_path)
    (tmp_path / "sac").mkdir()
    preset_path("sac", "Hopper-v5").write_text("settings: {algo.lrr: 1}\nsource: here\n")
    with pytest.raises(ConfigError, match="preset: .*Hopper-v5.yaml.*algo.lrr"):
        compose(["env=Hopper-v5"])
    preset_path("sac", "Hopper-v5").write_text("settings: [")
    with pytest.raises(ConfigError, match="does not read as a preset"):
        compose(["env=Hopper-v5"])


def test_help_lists_every_preset(capsys):
    assert main(["train", "--help"]) == 0
    assert "algo=sac env=Hopper-v5: algo.lr=0.001 algo.fixed_alpha=true" in capsys.readouterr().out


def test_a_preset_may_set_the_envs_arguments_and_says_them_as_the_command_line_would(tmp_path, monkeypatch):
    """An env's constructor arguments are no field of the schema (``env_kwargs`` is open); a
    preset sets them as ``+env_kwargs.NAME=VALUE`` does, and its line is words a user can paste."""
    monkeypatch.setattr("pipeline.config.PRESETS", tmp_path)
    (tmp_path / "sac").mkdir()
    preset_path("sac", "Ant-v5").write_text(
        "source: here\nsettings:\n  env_kwargs.include_cfrc_ext_in_observation: false\n  algo.log_sigma_bounds: [-20, 2]\n")
    cfg = compose(["env=Ant-v5"])
    assert cfg.env_kwargs == {"include_cfrc_ext_in_observation": False} and list(cfg.algo.log_sigma_bounds) == [-20, 2]
    words = cfg.preset_choice.partition("): ")[2].partition(" (each")[0].split()
    assert words == ["env_kwargs.include_cfrc_ext_in_observation=false", "algo.log_sigma_bounds=[-20,2]"]
    pasted = compose(["env=Ant-v5", "preset=none", *words])
    assert (pasted.env_kwargs, pasted.algo) == (cfg.env_kwargs, cfg.algo)
    given = compose(["env=Ant-v5", "+env_kwargs.include_cfrc_ext_in_observation=true"])
    assert given.env_kwargs == {"include_cfrc_ext_in_observation": True} and "env_kwargs" not in given.preset_choice


def test_ants_preset_leaves_the_contact_forces_out_and_clamps_log_sigma_at_hoppers_settings():
    cfg, hopper = compose(["env=Ant-v5"]), compose(["env=Hopper-v5"])
    assert cfg.env_kwargs == {"include_cfrc_ext_in_observation": False}
    assert list(cfg.algo.log_sigma_bounds) == [-20, 2] and hopper.algo.log_sigma_bounds is None
    assert (cfg.algo.lr, cfg.algo.fixed_alpha, cfg.algo.alpha_init) == (1e-3, True, 0.2)
    assert (cfg.collector, cfg.publish_every) == (hopper.collector, hopper.publish_every)
    assert "preset for Ant-v5 (configs/presets/sac/Ant-v5.yaml" in cfg.preset_choice
    assert compose(["env=Ant-v5", "preset=none"]).env_kwargs == {}
