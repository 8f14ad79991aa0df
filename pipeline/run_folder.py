"""A run folder's claim, its name, what a resume must keep, and its strict JSON."""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import math
from datetime import datetime
from pathlib import Path

from collectors.rate_limiter import InsertGate
from pipeline.config import ConfigError, TrainConfig

log = logging.getLogger("offpolicy")


def default_run_dir(cfg: TrainConfig) -> Path:
    return Path("runs") / f"{cfg.algo.name}-{cfg.env}-{datetime.now():%Y%m%d-%H%M%S}"


@contextlib.contextmanager
def claimed(run_dir: Path):
    """The run folder, created and locked for this process: a second training into the same
    folder would share its gate and wipe its buffer, so it stops in one line instead."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        lock = open(run_dir / ".lock", "a")
    except OSError as err:
        raise ConfigError(f"run_dir: cannot write to {str(run_dir)!r} ({err.strerror or err})") from None
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"run_dir: {str(run_dir)!r} is in use by another training") from None
        yield


#: What a run writes into its folder (``offpolicy learning`` adds its eval curve).
RUN_FOLDER_ENTRIES = frozenset({".lock", "config.yaml", "tb", "checkpoints", "summary.json", "buffer", "faults",
                                "insert_gate", "eval_curve.json"})


def check_only_run_files(run_dir: Path) -> None:
    """A new run rewrites its folder's buffer and faults: a folder holding anything a run does
    not write stops it in one line."""
    if not run_dir.is_dir():  # a file of that name: the claim says it cannot be written
        return
    foreign = sorted(entry.name for entry in run_dir.iterdir() if entry.name not in RUN_FOLDER_ENTRIES)
    if foreign:
        raise ConfigError(f"run_dir: {str(run_dir)!r} holds {foreign[0]!r}, which is not a run's; give a new or empty "
                          "folder")


def check_buffer_fits(saved: dict | None, replay) -> None:
    """A resume keeps the buffer's layout: its capacity, the steps its transitions span, and
    whether it holds priorities."""
    if saved is None:  # stopped before its first batch: nothing stored yet
        return
    if saved["capacity"] != replay.capacity:
        raise ConfigError(f"replay.capacity: the run's buffer holds {saved['capacity']} frames at most; resume keeps it "
                          f"(got {replay.capacity})")
    if saved.get("n_step", 1) != replay.n_step:
        raise ConfigError(f"replay.n_step: the run's transitions span {saved.get('n_step', 1)} steps; resume keeps it "
                          f"(got {replay.n_step})")
    if ("priorities" in saved) != replay.prioritized:
        raise ConfigError(f"replay.prioritized: the run's buffer is {'prioritized' if 'priorities' in saved else 'uniform'}; "
                          f"resume keeps it (got {str(replay.prioritized).lower()})")


def frames_lost(gate_file: Path, checkpoint_frames: int) -> int:
    """Frames the killed run collected after its last checkpoint: its gate file outlives it."""
    if not gate_file.exists():  # the run ended cleanly: its final checkpoint holds everything
        return 0
    lost = max(0, InsertGate.read_claimed(gate_file) - checkpoint_frames)
    log.warning("the previous run was killed: about %d frames collected after its last checkpoint are lost", lost)
    return lost


def strict_json(data, **kwargs) -> str:
    """JSON that strict parsers accept: a figure that was never measured (NaN) is ``null``."""
    def finite(value):
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: finite(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [finite(v) for v in value]
        return value

    return json.dumps(finite(data), allow_nan=False, **kwargs)
