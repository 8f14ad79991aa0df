"""What an algorithm is to the pipeline, in one object registered once: its ``algo.*`` fields
(a dataclass of its own, so that the schema refuses a field it does not read), its networks,
its loss and the loss's arguments, and how its workers explore.

Nothing here imports torch at import time: the config and the CLI read the registry before
torch is needed. The network builders are imported when an algorithm builds.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from dataclasses import dataclass
from typing import Any, ClassVar

from collectors.errors import ConfigError
from pipeline.fields import doc

LOSS_FUNCTIONS = ("l2", "smooth_l1", "l1")


@dataclass
class AlgoConfig:
    """The fields every algorithm reads; an algorithm's own dataclass adds its own."""

    name: str = doc("the algorithm (the algo group's option that chose it)", "sac")
    lr: float = doc("Adam learning rate, shared by actor, critics and alpha", 3e-4)
    gamma: float = doc("discount factor γ", 0.99)
    tau: float = doc("soft target update coefficient τ", 0.005)
    batch_size: int = doc("transitions per update B", 256)
    width: int = doc("hidden units per layer", 256)
    depth: int = doc("hidden layers", 2)
    loss_function: str = doc("the critics' regression: l2 (the papers' squared error), smooth_l1 or l1", "l2")

    #: fields that must be > 0 and finite
    POSITIVE: ClassVar[tuple[str, ...]] = ("batch_size", "width", "depth", "lr")

    def validate(self) -> None:
        """Ranges and choices no type can say. Raises ConfigError naming the field."""
        for name in self.POSITIVE:
            value = getattr(self, name)
            if not 0 < value < math.inf:
                raise ConfigError(f"algo.{name}: must be > 0 and finite, got {value}")
        if self.loss_function not in LOSS_FUNCTIONS:
            raise ConfigError(f"algo.loss_function: {self.loss_function!r}; accepted: {', '.join(LOSS_FUNCTIONS)}")
        if not 0 <= self.gamma <= 1:
            raise ConfigError(f"algo.gamma: must be in [0, 1], got {self.gamma}")
        if not 0 < self.tau <= 1:
            raise ConfigError(f"algo.tau: must be in (0, 1], got {self.tau}")


class Algorithm:
    """One algorithm as the pipeline builds it. A subclass names its config dataclass and its
    loss, and overrides the builders where it departs from a tanh-normal or deterministic actor
    beside stacked Q critics."""

    name: ClassVar[str]
    #: its ``algo.*`` fields
    config: ClassVar[type[AlgoConfig]]
    #: ``module:Class`` of the loss, named so that reading the registry imports no torch
    loss: ClassVar[str]
    #: TorchRL's own loss of the algorithm, which the bench measures beside it ("" for none)
    torchrl_loss: ClassVar[str] = ""
    #: a policy that explores by sampling itself (SAC), or a deterministic one plus action noise
    stochastic: ClassVar[bool]
    #: the deterministic policy an evaluation and an export run, in words
    policy: ClassVar[str]
    #: its values where they differ from its config dataclass's defaults (its option of the algo group)
    defaults: ClassVar[dict[str, Any]] = {}
    #: where the papers differ from TorchRL's defaults, the papers' choice, passed to the loss
    paper_settings: ClassVar[dict[str, Any]] = {}
    #: in the bench's learner rows and the learning grid
    benchmarked: ClassVar[bool] = True

    def node(self) -> AlgoConfig:
        """Its option of the algo group: its config with its own values."""
        return self.config(name=self.name, **self.defaults)

    def loss_class(self, torchrl: bool = False) -> type:
        """Its loss class, or TorchRL's loss of the same algorithm."""
        module, _, name = (self.torchrl_loss if torchrl else self.loss).partition(":")
        return getattr(importlib.import_module(module), name)

    def actor(self, a: AlgoConfig, info):
        raise NotImplementedError

    def networks(self, a: AlgoConfig, info) -> tuple[Any, Any, Any]:
        """(actor, one Q critic the loss stacks, V(s) or None), sized from the env."""
        from losses import make_qvalue

        return self.actor(a, info), make_qvalue(info.obs_dim, info.action_spec.shape[-1], a.width, a.depth), None

    def loss_kwargs(self, a: AlgoConfig) -> dict[str, Any]:
        """Its fields as the loss's keyword arguments (a loss drops those it does not take)."""
        return {"gamma": a.gamma, "loss_function": a.loss_function}

    def exploration(self, actor, action_spec, a: AlgoConfig):
        """The policy its workers act with: the actor, its exploration, and the version tag."""
        from collectors.exploration import exploration_policy

        return exploration_policy(actor, action_spec, self.stochastic)


#: every algorithm the config, the builder, the bench and the learning grid know, by name
ALGORITHMS: dict[str, Algorithm] = {}


def register(algorithm: Algorithm) -> Algorithm:
    """Make ``algorithm`` an option of ``algo=``: the one line an algorithm's module ends with."""
    known = ALGORITHMS.get(algorithm.name)
    if known is not None and type(known).__qualname__ != type(algorithm).__qualname__:
        raise ValueError(f"algorithm {algorithm.name!r} is registered already, by {type(known).__qualname__}")
    ALGORITHMS[algorithm.name] = algorithm
    return algorithm


def readers(field: str) -> list[str]:
    """The algorithms whose config has ``field``."""
    return [name for name, a in ALGORITHMS.items() if field in {f.name for f in dataclasses.fields(a.config)}]
