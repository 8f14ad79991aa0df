"""Command-line parsing shared by ``offpolicy``'s subcommands (train/eval, bench, learning)."""

from __future__ import annotations

import argparse


class Parser(argparse.ArgumentParser):
    """argparse, with its errors in one line (it prints the usage before them)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value
