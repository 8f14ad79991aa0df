"""A wheel, not the source checkout: it carries its configs and trains from another directory."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _wheel(out: Path) -> Path:
    """Built from a copy of the sources, so that setuptools' build/ never lands in the checkout."""
    source = out / "source"
    for name in ("pipeline", "collectors", "losses", "configs"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(source), "-w", str(out)],
        check=True,
    )
    (wheel,) = out.glob("offpolicy-*.whl")
    return wheel


def test_the_wheel_holds_every_config(tmp_path):
    """The grids, the algo options and the published reference curves."""
    names = set(zipfile.ZipFile(_wheel(tmp_path)).namelist())
    configs = {str(p.relative_to(ROOT / "configs")) for p in (ROOT / "configs").rglob("*") if p.suffix in (".yaml", ".json")}
    assert configs and {f"pipeline/configs/{c}" for c in configs} <= names


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_a_wheel_in_a_fresh_venv_trains_from_another_directory(tmp_path):
    """pip installs the wheel and its dependencies (torch's some GB) into a new venv; the venv
    is removed afterwards, whatever the outcome."""
    venv = tmp_path / "venv"
    try:
        wheel = _wheel(tmp_path / "dist")
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([venv / "bin" / "pip", "install", "-q", str(wheel)], check=True, timeout=1200)
        work = tmp_path / "elsewhere"
        work.mkdir()
        result = subprocess.run(
            [venv / "bin" / "offpolicy", "train", "total_frames=700", "init_random_frames=300", "eval_every=10000",
             "collector.workers=1", "logger.progress=false", f"run_dir={work / 'run'}"],
            cwd=work, capture_output=True, text=True, timeout=600,
        )
        assert result.returncode == 0, result.stderr[-2000:]
        summary = json.loads((work / "run" / "summary.json").read_text())
        assert summary["exit_code"] == 0 and summary["updates"] >= 300
    finally:
        shutil.rmtree(venv, ignore_errors=True)
