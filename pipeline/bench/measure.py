"""What every part of the bench measures with: interleaved timing rounds and their medians, the
pause between parts, and the report (the machine, then each part's figures) it prints and writes.
"""

from __future__ import annotations

import json
import platform
import statistics
import time
from collections.abc import Callable, Hashable
from pathlib import Path

import torch


def sync(device: torch.device | None) -> None:
    """Wait for a GPU's queued work, so that the clock reads what it ran."""
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def interleaved_rounds(
    works: dict[Hashable, Callable[[], object]], rounds: int, calls: int, device: torch.device | None = None,
) -> dict[Hashable, list[float]]:
    """Seconds a call of each work, in ``rounds`` rounds that each run every work ``calls`` times
    in turn: this machine's speed drifts within minutes, and interleaving lets the drift reach
    every work alike, where timing one after the other would read it as a ratio."""
    seconds: dict[Hashable, list[float]] = {key: [] for key in works}
    for _ in range(rounds):
        for key, work in works.items():
            sync(device)
            start = time.perf_counter()
            for _ in range(calls):
                work()
            sync(device)
            seconds[key].append((time.perf_counter() - start) / calls)
    return seconds


def median_seconds(work: Callable[[], object], calls: int) -> float:
    """The median of ``calls`` timed calls: one slow call (a page fault, a neighbour) moves it little."""
    return statistics.median(interleaved_rounds({"work": work}, calls, 1)["work"])


def settle(seconds: float = 2.0) -> None:
    """Wait for exited workers to be reaped, then idle: a learner measured right after a
    collection ran at 82 updates/s, and at 122 after 5 s more (the workers' teardown)."""
    import multiprocessing

    for child in multiprocessing.active_children():
        child.join(timeout=10)
    time.sleep(seconds)


class Report:
    """A bench's figures: the JSON's records and the printed sections, in the order the parts
    ran, headed by the machine that measured them (a rate means little without it)."""

    def __init__(self) -> None:
        threads = torch.get_num_threads()
        self.records: dict = {"machine": platform.platform(), "cpu_threads": threads, "torch": torch.__version__}
        self.sections = [f"machine: {platform.processor() or platform.machine()}, {threads} threads, torch {torch.__version__}"]

    def add(self, text: str, **records) -> None:
        """A part's section of the printed text, and its records under their keys."""
        self.records.update(records)
        self.sections.append(text)

    def publish(self, md: str | None, json_path: str | None) -> None:
        """Prints the sections; writes them to ``md`` and the records to ``json_path`` when given."""
        text = "\n\n".join(self.sections)
        print(text)
        if md:
            Path(md).write_text(text + "\n")
        if json_path:
            Path(json_path).write_text(json.dumps(self.records, indent=2))
