"""The algorithms the pipeline builds, in one registry that the config, the builder, the bench
and the learning grid read: each one's loss class, policy kind, config fields and the papers'
settings its configs pass.

The loss classes are named, not imported: the config and the CLI read this module before torch
is needed.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

_SHARED = frozenset({"name", "lr", "gamma", "tau", "batch_size", "width", "depth", "loss_function"})
_SAC = _SHARED | {"num_qvalue_nets", "alpha_init", "fixed_alpha", "target_entropy"}
_NOISE = frozenset({"exploration_noise", "ou_noise"})


@dataclass(frozen=True)
class Algorithm:
    name: str
    #: ``module:Class`` of the loss
    loss: str
    #: a tanh-normal policy that explores by sampling (SAC), or a deterministic one plus action noise
    stochastic: bool
    #: the ``algo.*`` fields it reads; the others belong to another algorithm
    reads: frozenset[str]
    #: where the papers differ from TorchRL's defaults, the papers' choice, passed explicitly
    paper_settings: dict = field(default_factory=dict)
    #: its ``algo.*`` values where they differ from ``AlgoConfig``'s defaults (its config group)
    config: dict = field(default_factory=dict)
    #: SAC v1's state value V(s) beside the critics
    value_network: bool = False
    #: in the learning benchmark's grid and the bench's learner rows
    benchmarked: bool = True

    def loss_class(self) -> type:
        module, _, name = self.loss.partition(":")
        return getattr(importlib.import_module(module), name)


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("sac", "losses:SACLoss", stochastic=True, reads=_SAC),
        Algorithm("td3", "losses:TD3Loss", stochastic=False,
                  reads=_SHARED | _NOISE | {"num_qvalue_nets", "policy_delay", "policy_noise", "noise_clip"},
                  # Fujimoto et al. 2018's code: the smoothing noise in action half-ranges
                  paper_settings={"relative_noise": True}),
        # DDPG reads no critic count, delay or smoothing: one critic, an actor step every update
        Algorithm("ddpg", "losses:DDPGLoss", stochastic=False, reads=_SHARED | _NOISE,
                  # Lillicrap et al. 2015: a target actor (TorchRL's DDPGLoss bootstraps from the online one)
                  paper_settings={"delay_actor": True},
                  # fixed by DDPGLoss, written out so that the saved config says what ran
                  config={"num_qvalue_nets": 1, "policy_delay": 1, "policy_noise": 0.0}),
        Algorithm("sac_v1", "losses:SACLoss", stochastic=True, reads=_SAC, value_network=True, benchmarked=False,
                  # Haarnoja et al. 2018: every critic on the whole batch, V the only target network
                  paper_settings={"paper_v1": True, "delay_qvalue": False, "delay_actor": False},
                  # α = 0.2 is the paper's reward scale 5 on most MuJoCo tasks (α = 1 / reward scale)
                  config={"alpha_init": 0.2, "fixed_alpha": True}),
    )
}
ALGOS = tuple(ALGORITHMS)
BENCHMARKED = tuple(name for name, a in ALGORITHMS.items() if a.benchmarked)
