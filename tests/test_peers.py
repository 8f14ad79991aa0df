"""``offpolicy bench --parts peers``: each peer measured or skipped with its reason, and the
ratio of offpolicy to each."""

from __future__ import annotations

import importlib.util

import pytest

from pipeline.bench import peers
from pipeline.machine import ENVS_PER_WORKER

SOTA = peers.Path(__file__).resolve().parents[2] / "shared" / "anchors" / "torchrl-sota-sac"


def test_the_sota_script_is_skipped_without_its_folder(tmp_path):
    assert "--sota-sac" in peers.torchrl_sota(None, "Pendulum-v1", 1000)["skipped"]
    assert "has no sac.py" in peers.torchrl_sota(str(tmp_path), "Pendulum-v1", 1000)["skipped"]


@pytest.mark.parametrize("library, module", [("sb3", "stable_baselines3"), ("sbx", "sbx")])
def test_a_library_not_installed_is_skipped_with_how_to_install_it(library, module):
    if importlib.util.find_spec(module) is not None:
        pytest.skip(f"{module} is installed here")
    assert "pip install 'offpolicy[bench,sbx]'" in peers.stable_baselines(library, "Pendulum-v1", 100)["skipped"]


@pytest.mark.slow
@pytest.mark.parametrize("library, module", [("sb3", "stable_baselines3"), ("sbx", "sbx")])
def test_a_peer_is_timed_and_leaves_no_log_folder(library, module, tmp_path, monkeypatch):
    """Stable-Baselines' default logger makes a folder under the temp dir at every ``learn``."""
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed here")
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    row = peers.stable_baselines(library, "Pendulum-v1", 100)
    assert row.get("updates_per_s", 0) > 0, row
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith("SB3-")]  # the logger's folder name


def test_the_table_gives_offpolicy_over_each_peer_and_no_verdict():
    report = peers.combine_rounds("HalfCheetah-v5", [{
        "offpolicy": {"updates_per_s": 120.0, "workers": 1, "envs_per_worker": 16, "compile": True},
        "sbx": {"updates_per_s": 100.0, "versions": {"sbx-rl": "0.28.0", "jax": "0.10.2"}},
        "sb3": {"updates_per_s": 50.0}, "torchrl_sota": {"skipped": "no folder"}}])
    table = peers.markdown(report)
    assert "| | updates/s | offpolicy ÷ it |" in table
    assert "| offpolicy, defaults (1 × 16 envs, compile=true) | 120.0 | – |" in table
    assert "| SBX (JAX) | 100.0 | 1.20× |" in table
    assert "| Stable-Baselines3 | 50.0 | 2.40× |" in table
    assert "| TorchRL sota-implementations/sac/sac.py | skipped: no folder | – |" in table
    assert report["sbx"]["offpolicy_over_it"] == 1.2 and report["sb3"]["offpolicy_over_it"] == 2.4
    assert "target" not in table and "met" not in table
    assert table.endswith("Versions: SBX (JAX): sbx-rl 0.28.0, jax 0.10.2")  # each peer's, beside its figure


def test_rounds_alternate_offpolicy_and_take_the_median_of_each_rounds_ratio(monkeypatch):
    """The machine slows between rounds: each round's own ratio is the measure, not the ratio of
    the medians, and offpolicy runs last, then first, so a steady drift favours neither side."""
    calls, rates = [], {"sbx": iter([100.0, 80.0, 90.0]), "sb3": iter([50.0, 40.0, 45.0]), "offpolicy": iter([120.0, 90.0, 99.0])}
    def peer(library, env_id, steps):
        calls.append(library)
        return {"updates_per_s": next(rates[library])}
    def offpolicy_run(env_id, frames):
        calls.append("offpolicy")
        return {"updates_per_s": next(rates["offpolicy"]), "workers": 1, "envs_per_worker": 16, "compile": True}
    monkeypatch.setattr(peers, "stable_baselines", peer)
    monkeypatch.setattr(peers, "offpolicy", offpolicy_run)
    report = peers.bench_peers("HalfCheetah-v5", 100, 1000, None, rounds=3)
    assert [c for c in calls if c in ("offpolicy", "sbx")] == ["sbx", "offpolicy", "offpolicy", "sbx", "sbx", "offpolicy"]
    assert report["offpolicy"]["updates_per_s"] == 99.0 and report["sbx"]["updates_per_s"] == 90.0
    assert report["sbx"]["rounds_offpolicy_over_it"] == [1.2, 1.125, 1.1]
    assert report["sbx"]["offpolicy_over_it"] == 1.125  # the ratio of the medians would say 1.10
    assert "no --sota-sac folder" in report["torchrl_sota"]["skipped"] and report["torchrl_sota"]["offpolicy_over_it"] is None
    table = peers.markdown(report)
    assert "3 rounds, medians" in table
    assert "| SBX (JAX) | 90.0 (100.0, 80.0, 90.0) | 1.12× (1.20, 1.12, 1.10) |" in table


@pytest.mark.slow
def test_offpolicy_runs_with_the_defaults_and_says_its_shape():
    row = peers.offpolicy("Pendulum-v1", 1600)
    assert row["updates_per_s"] > 0 and row["workers"] >= 1 and row["envs_per_worker"] == ENVS_PER_WORKER
    assert set(row["versions"]) == {"offpolicy", "torch", "torchrl"} and row["versions"]["torch"].startswith("2.")
    assert row["compile"] is False  # 600 updates: too few to pay for a compilation


@pytest.mark.parametrize("long_run_s, expected", [(20.0, 100.0), (5.0, None)])
def test_the_sota_rate_drops_the_warm_up_run_and_refuses_a_shorter_long_run(tmp_path, monkeypatch, long_run_s, expected):
    """The first run in a process tree paid one-off costs and once made the short run the
    longer one: a negative rate. It is discarded, and a long run no longer than the short one
    (the machine's speed changed) is refused by name rather than printed as a rate."""
    (tmp_path / "sac.py").write_text("")
    lengths, clock = iter([100.0, 10.0, long_run_s]), [0.0]
    def run(args, **kwargs):
        clock[0] += next(lengths)
        return peers.subprocess.CompletedProcess(args, 0, "", "")
    monkeypatch.setattr(peers.subprocess, "run", run)
    monkeypatch.setattr(peers.time, "perf_counter", lambda: clock[0])
    row = peers.torchrl_sota(str(tmp_path), "Pendulum-v1", 1000)
    if expected is None:
        assert "took no longer than its 2000-frame run (5.0 s, 10.0 s)" in row["skipped"]
    else:
        assert row["updates_per_s"] == expected and row["runs"] == {"2000": 10.0, "3000": 20.0}


@pytest.mark.slow
@pytest.mark.timeout(1200)  # three runs of TorchRL's script: over 300 s on 2 busy cores
@pytest.mark.skipif(not (SOTA / "sac.py").is_file(), reason="no copy of TorchRL's sota SAC script beside the repo")
def test_the_sota_script_is_timed_from_two_runs():
    row = peers.torchrl_sota(str(SOTA), "Pendulum-v1", 1000)
    assert row.get("updates_per_s", 0) > 0, row
    assert sorted(row["runs"]) == ["2000", "3000"]
