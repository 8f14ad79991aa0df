"""``offpolicy export``: a run's deterministic actor as ONNX or a ``torch.export`` program,
checked against the checkpoint's actor before it is written, with a JSON sidecar.

The exported program takes a float32 batch of observations ``(N, obs_dim)`` named
"observation" and returns the actions ``(N, act_dim)`` named "action", in the env's bounds: tanh
of the mean for SAC, μ(s) for TD3 and DDPG, as ``load_policy`` computes them. It is written to a
temporary file, run on observations from the checkpoint's replay buffer beside the actor, and
kept only if the two agree within the tolerance.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch

from collectors.envs import make_env
from losses import DeterministicPolicy
from pipeline.algos import ALGORITHMS
from pipeline.checkpoint import read_leaf
from pipeline.policy import Policy, RunError, TrainedRun, load_run
from pipeline.versions import STACK, package_versions

FORMATS = {"onnx": ".onnx", "pt2": ".pt2"}
#: The modules ONNX export and its check need (the ``export`` extra).
ONNX_MODULES = ("onnx", "onnxscript", "onnxruntime")
SAMPLES, TOLERANCE = 1000, 1e-5
QUIET = {"onnx_ir": logging.WARNING, "onnxscript": logging.WARNING,
         "torch.onnx._internal.exporter._registration": logging.ERROR}


def export_policy(run_dir: str | Path, format: str = "onnx", out: str | Path | None = None, force: bool = False,
                  checkpoint: str | Path | None = None, imports: tuple[str, ...] = (),
                  samples: int = SAMPLES, tolerance: float = TOLERANCE) -> dict:
    """Export ``run_dir``'s actor at ``checkpoint`` (None: the newest that verifies) to ``out``
    (default ``RUN_DIR/policy.onnx`` or ``.pt2``) and ``out + ".json"``; returns the sidecar.

    Raises:
        RunError: an unknown format, a missing extra, an output that exists (unless ``force``),
            a folder that is not a run or a checkpoint ``eval`` refuses, or a program that does
            not agree with the actor.
    """
    if format not in FORMATS:
        raise RunError(f"export: unknown format {format!r}; accepted: {', '.join(FORMATS)}")
    if format == "onnx":
        missing = [m for m in ONNX_MODULES if importlib.util.find_spec(m) is None]
        if missing:
            raise RunError(f"export: --format onnx needs {missing[0]}: pip install 'offpolicy[export]'")
    run_dir = Path(run_dir)
    out = Path(out) if out else run_dir / f"policy{FORMATS[format]}"
    sidecar = out.with_name(out.name + ".json")
    for path in (out, sidecar):
        if path.exists() and not force:
            raise RunError(f"export: {str(path)!r} exists (--force replaces it)")
    if not out.parent.is_dir():
        raise RunError(f"export: {str(out.parent)!r} is not a folder")
    run = load_run(run_dir, checkpoint, imports, with_buffer=True, command="export")
    policy = Policy(run.actor(), run.info, run.run_dir, run.checkpoint.path)
    observations, source = held_out_observations(run, samples)
    expected = policy.act(observations)
    module = DeterministicPolicy(policy.module).eval()
    tmp = out.with_name(f".tmp-{os.getpid()}-{out.name}")
    try:
        with torch.no_grad():
            (_onnx if format == "onnx" else _pt2)(module, observations, tmp)
        actual = _run_exported(format, tmp, observations)
        diff = float((actual - expected).abs().max())
        if not diff <= tolerance:
            raise RunError(f"export: the {format} program differs from the checkpoint's actor by {diff:.3g} "
                           f"(max |Δ| over {len(observations)} observations; tolerance {tolerance:g}): not written")
        meta = _sidecar(run, policy, format, out, tmp, diff, tolerance, len(observations), source)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    tmp_sidecar = sidecar.with_name(f".tmp-{os.getpid()}-{sidecar.name}")
    tmp_sidecar.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp_sidecar, sidecar)
    return meta


def held_out_observations(run: TrainedRun, n: int) -> tuple[torch.Tensor, str]:
    """``n`` observations the actor met: drawn from the checkpoint's replay buffer (without
    replacement, a fixed draw), topped up from random-action episodes where it holds fewer."""
    stored = read_leaf(run.checkpoint, ("observation",))
    if stored is not None and len(stored):
        rows = torch.randperm(len(stored), generator=torch.Generator().manual_seed(0))[:n]
        stored = stored[rows].to(torch.float32)
    else:
        stored = torch.empty(0, run.info.obs_dim)
    if len(stored) >= n:
        return stored, "replay buffer"
    env = make_env(run.cfg.env, env_kwargs=run.cfg.env_kwargs)
    try:
        env.set_seed(run.cfg.seed + 30_000)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(run.cfg.seed)
            rollout = env.rollout(n - len(stored), break_when_any_done=False)
    finally:
        env.close()
    source = "replay buffer and random-action episodes" if len(stored) else "random-action episodes"
    return torch.cat([stored, rollout.get("observation").to(torch.float32)]), source


def _pt2(module: torch.nn.Module, observations: torch.Tensor, path: Path) -> None:
    batch = torch.export.Dim("batch", min=1)
    program = torch.export.export(module, (observations,), dynamic_shapes=({0: batch},))
    torch.export.save(program, path)


def _onnx(module: torch.nn.Module, observations: torch.Tensor, path: Path) -> None:
    # The exporter's passes log each step at INFO, and a warning for every torchvision operator
    # it cannot register: none of it concerns an MLP.
    for name, level in QUIET.items():
        logging.getLogger(name).setLevel(level)
    batch = torch.export.Dim("batch", min=1)
    program = torch.onnx.export(module, (observations,), dynamo=True, input_names=["observation"],
                                output_names=["action"], dynamic_shapes=({0: batch},), verbose=False)
    program.save(str(path))


@torch.no_grad()
def _run_exported(format: str, path: Path, observations: torch.Tensor) -> torch.Tensor:
    """The written file, loaded back as a user would, on the observations."""
    if format == "pt2":
        return torch.export.load(path).module()(observations)
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (action,) = session.run(["action"], {"observation": observations.numpy()})
    return torch.from_numpy(np.asarray(action))


def _sidecar(run: TrainedRun, policy: Policy, format: str, out: Path, tmp: Path, diff: float, tolerance: float,
             samples: int, source: str) -> dict:
    versions = package_versions(*STACK, *(("onnx", "onnxscript", "onnxruntime") if format == "onnx" else ()))
    checkpoint = run.checkpoint.path
    return {
        "format": format,
        "file": out.name,
        "sha256": _sha256(tmp),
        "env": run.cfg.env,
        "env_kwargs": dict(run.cfg.env_kwargs),
        "algo": run.cfg.algo.name,
        "policy": ALGORITHMS[run.cfg.algo.name].policy,
        "input": {"name": "observation", "dtype": "float32", "shape": ["batch", *policy.observation_shape]},
        "output": {"name": "action", "dtype": "float32", "shape": ["batch", *policy.action_shape],
                   "low": policy.action_low.tolist(), "high": policy.action_high.tolist()},
        "source": {"run_dir": str(run.run_dir.resolve()), "checkpoint": str(checkpoint.resolve()),
                   "frames": int(run.checkpoint.state["progress"]["frames"]),
                   "manifest_sha256": _sha256(checkpoint / "MANIFEST.json")},
        "check": {"observations": samples, "from": source, "max_abs_diff": diff, "tolerance": tolerance},
        "versions": versions,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()
