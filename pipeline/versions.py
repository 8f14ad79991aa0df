"""The versions of the packages behind a result: a run's summary, a learning table and an exported
policy say which torch, TorchRL, gymnasium and MuJoCo made them. The same env id is not the same
env under another MuJoCo: Ant's episodes under 2.3.7 and 4.2 part at the first contact
(docs/results/mujoco-versions-2026-12-25.md)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

#: The packages a run's numbers depend on.
STACK = ("offpolicy", "torch", "torchrl", "tensordict", "gymnasium", "mujoco")


def package_versions(*packages: str) -> dict[str, str | None]:
    """Each package's installed version, None where it is not installed."""
    found = {}
    for package in packages:
        try:
            found[package] = version(package)
        except PackageNotFoundError:
            found[package] = None
    return found


def versions_line(versions: dict[str, str | None]) -> str:
    """``torch 2.14.1, mujoco 4.2.0``: the installed ones, in their order."""
    return ", ".join(f"{package} {v}" for package, v in versions.items() if v)
