"""The algorithm registry: one spec per algorithm, and a new one from a module of its own."""

from __future__ import annotations

import dataclasses
import importlib
import re
import sys
from pathlib import Path

import pytest

from pipeline.algos import ALGORITHMS, AlgoConfig
from pipeline.cli import main
from pipeline.config import ConfigError, compose
from helpers import children, run

PIPELINE = Path(__file__).resolve().parent.parent / "pipeline"


@pytest.fixture
def crossq():
    """Registered for one test only: the others see the built-in algorithms."""
    module = importlib.import_module("crossq_algorithm")  # its last line registers it
    assert type(ALGORITHMS["crossq"]) is module.CrossQ
    yield module
    del ALGORITHMS["crossq"]
    sys.modules.pop("crossq_algorithm", None)


def test_each_algorithm_refuses_the_fields_it_does_not_read():
    """A field of another algorithm is refused by the chosen one's schema, naming who reads it."""
    for name, algorithm in ALGORITHMS.items():
        own = {f.name for f in dataclasses.fields(algorithm.config)}
        assert {f.name for f in dataclasses.fields(AlgoConfig)} <= own
        cfg = compose([f"algo={name}"])
        assert type(cfg.algo) is algorithm.config and cfg.algo.name == name
        for other in ALGORITHMS.values():
            for field in {f.name for f in dataclasses.fields(other.config)} - own:
                with pytest.raises(ConfigError, match=rf"algo\.{field}: algo={name} does not read it \(read by algo="):
                    compose([f"algo={name}", f"+algo.{field}=1"])


def test_no_code_outside_the_specs_tests_an_algorithm_s_name():
    """Adding an algorithm touches its own module: nothing else branches on a name."""
    names = "|".join(ALGORITHMS)

    pattern = re.compile(rf"""(==|!=|startswith\()\s*["']({names})["']|["']({names})["']\s*(==|!=)""")
    offenders = [f"{path.relative_to(PIPELINE.parent)}:{i}" for path in sorted(PIPELINE.rglob("*.py"))
                 if "algos" not in path.parts
                 for i, line in enumerate(path.read_text().splitlines(), 1) if pattern.search(line)]
    assert not offenders, offenders


def test_a_registered_algorithm_trains_evaluates_and_is_listed(crossq, tmp_path, capsys):
    """CrossQ from tests/crossq_algorithm.py alone: its option, its fields, its networks and its
    loss reach the run; the others refuse its field; --help lists it."""
    summary = run(tmp_path, "algo=crossq", "algo.critic_width=64", "total_frames=1000", "eval_every=10000")
    assert summary["exit_code"] == 0 and summary["updates"] >= 500, summary
    assert summary["algo"] == "crossq"
    saved = (Path(summary["run_dir"]) / "config.yaml").read_text()
    assert "critic_width: 64" in saved and "name: crossq" in saved
    assert main(["eval", summary["run_dir"], "--episodes", "1"]) == 0
    with pytest.raises(ConfigError, match=r"algo\.critic_width: algo=sac does not read it \(read by algo=crossq\)"):
        compose(["+algo.critic_width=64"])
    capsys.readouterr()
    assert main(["train", "--help"]) == 0
    out = capsys.readouterr().out
    assert "algo=crossq" in out and "algo.critic_width" in out
    assert not children()


def test_an_unknown_algorithm_in_a_saved_config_is_one_line(tmp_path):
    (tmp_path / "config.yaml").write_text("algo:\n  name: crossq\n")
    with pytest.raises(ConfigError, match=r"^algo\.name: 'crossq' is not one of sac, sac_v1, td3, ddpg$"):
        compose([], base=tmp_path / "config.yaml")


def test_a_saved_config_with_every_algorithm_s_fields_resumes_as_its_own(tmp_path):
    """A run folder's config.yaml written when one schema held every algorithm's fields (DDPG's
    saved its critic count, delay and smoothing noise): those it never read are dropped; a field
    no algorithm has is still refused."""
    saved = tmp_path / "config.yaml"
    saved.write_text("algo:\n  name: ddpg\n  lr: 0.001\n  num_qvalue_nets: 1\n  policy_delay: 1\n  policy_noise: 0.0\n"
                     "  alpha_init: 1.0\n  exploration_noise: 0.2\nenv: Pendulum-v1\n")
    cfg = compose([], base=saved)
    assert type(cfg.algo) is ALGORITHMS["ddpg"].config and cfg.algo.lr == 0.001 and cfg.algo.exploration_noise == 0.2
    assert not hasattr(cfg.algo, "policy_delay")
    saved.write_text("algo:\n  name: ddpg\n  bogus: 1\nenv: Pendulum-v1\n")
    with pytest.raises(ConfigError, match=r"^algo\.bogus: algo=ddpg does not read it$"):
        compose([], base=saved)
