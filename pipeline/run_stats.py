"""A run's counters (checkpointed) and one session's measurements (logged and summarized)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class Progress:
    """The run's counters: saved in every checkpoint, restored on resume."""

    frames: int = 0
    updates: int = 0
    wall_time_s: float = 0.0
    eval_return_mean: float = float("nan")
    eval_return_std: float = float("nan")
    eval_return_stderr: float = float("nan")
    eval_seed: int = -1  # the last evaluation's env seed: eval of this checkpoint draws the same episodes
    last_eval_frames: int = 0
    last_checkpoint_frames: int = 0
    last_log_frames: int = 0
    resumes: int = 0  # sessions after the first: a learning result says that it was resumed

    @classmethod
    def from_state(cls, saved) -> "Progress":
        """The counters a checkpoint holds; ValueError unless each is a field of its own type."""
        fields = cls.__dataclass_fields__
        if not (isinstance(saved, dict) and set(saved) <= set(fields)
                and all(type(v) is type(fields[k].default) for k, v in saved.items())):
            raise ValueError("its counters are not of the form offpolicy writes")
        return cls(**saved)


class StatsMeter:
    """Means of each update's scalars since the last log; sums stay on the device until read."""

    def __init__(self):
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = {}

    def add(self, stats) -> None:
        for key, value in stats.items():
            self.sums[key] = self.sums[key] + value if key in self.sums else value.clone()
            self.counts[key] = self.counts.get(key, 0) + 1

    def pop_means(self) -> dict[str, float]:
        means = {k: float(v) / self.counts[k] for k, v in self.sums.items()}
        self.sums.clear()
        self.counts.clear()
        return means


@dataclass
class SessionStats:
    """What one session measures: rates, weight pushes, policy lag, training returns, failures.

    The steady rates are those between the session's quarter and three-quarter marks of its
    frames: they leave out the start-up, a compilation and the last batches the learner trains
    alone.
    """

    frames: int  # where the session starts
    updates: int
    total_frames: int
    start: float = field(default_factory=time.monotonic)
    push_ms: list[float] = field(default_factory=list)  # each publish to every worker's acknowledgment
    lags: list[float] = field(default_factory=list)  # versions between the learner and the acting policy, per batch
    train_returns: list[float] = field(default_factory=list)
    failures: list[dict] = field(default_factory=list)
    restarts: int = 0
    learning_start: tuple[float, int] | None = None  # (time, updates) at the session's first update
    marks: list[tuple[float, int, int]] = field(default_factory=list)  # (time, frames, updates) at each quarter
    rates: dict = field(default_factory=lambda: {
        "env_frames_per_s": 0.0, "updates_per_s": 0.0, "updates_per_s_learning": 0.0, "utd_ratio": 0.0})
    meter: StatsMeter = field(default_factory=StatsMeter)
    #: Unix times of the session's first batch in the buffer, first and last update: what a
    #: start-up or a shutdown costs, read against the command's own start and exit.
    timeline: dict = field(default_factory=lambda: {"first_batch_at": None, "first_update_at": None,
                                                    "last_update_at": None})

    def __post_init__(self):
        self.quarters = [self.frames + (self.total_frames - self.frames) * k // 4 for k in (1, 3)]

    def updating(self, updates: int) -> None:
        """Before each update: the first one starts the learning clock."""
        self.timeline["last_update_at"] = time.time()
        if self.learning_start is None:
            self.learning_start = (time.monotonic(), updates)
            self.timeline["first_update_at"] = self.timeline["last_update_at"]

    def batch_arrived(self) -> None:
        """At each batch: the session's first, and the first after each restart (the failure's
        ``recovered_at``: a restart's cost is that minus its ``detected_at``)."""
        if self.timeline["first_batch_at"] is None:
            self.timeline["first_batch_at"] = time.time()
        if self.failures and "recovered_at" not in self.failures[-1]:
            self.failures[-1]["recovered_at"] = time.time()

    def measure(self, frames: int, updates: int, utd_ratio: float) -> dict:
        """The rates so far, after a batch."""
        now = time.monotonic()
        if len(self.marks) < len(self.quarters) and frames >= self.quarters[len(self.marks)]:
            self.marks.append((now, frames, updates))
        elapsed = now - self.start
        learning = now - self.learning_start[0] if self.learning_start else 0.0
        self.rates = {
            "env_frames_per_s": (frames - self.frames) / elapsed,
            "updates_per_s": (updates - self.updates) / elapsed,
            # Since the first update: without the workers' start-up and the random warm-up.
            "updates_per_s_learning": (updates - self.learning_start[1]) / learning if learning else 0.0,
            "utd_ratio": utd_ratio,
        }
        return self.rates

    def summary(self) -> dict:
        return {
            **self.rates,
            **self._steady(),
            "weight_push_ms_median": _quantile(self.push_ms, 0.5),
            "weight_push_ms_p95": _quantile(self.push_ms, 0.95),
            "policy_lag_mean": sum(self.lags) / len(self.lags) if self.lags else float("nan"),
            "worker_restarts": self.restarts,
            "worker_failures": self.failures,
            **self.timeline,
        }

    def _steady(self) -> dict:
        """Frames and updates per second between the quarter marks (NaN unless the run passed both)."""
        if len(self.marks) < 2 or self.marks[1][0] <= self.marks[0][0]:
            return {"env_frames_per_s_steady": float("nan"), "updates_per_s_steady": float("nan")}
        (t0, f0, u0), (t1, f1, u1) = self.marks
        return {"env_frames_per_s_steady": (f1 - f0) / (t1 - t0), "updates_per_s_steady": (u1 - u0) / (t1 - t0)}


def _quantile(values: list[float], q: float) -> float:
    return float(np.quantile(values, q)) if values else float("nan")
