"""DDPG (Lillicrap et al. 2015): one critic, an actor step every update, target networks for both."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.algos.base import register
from pipeline.algos.deterministic import Deterministic, NoiseConfig


@dataclass
class DDPGConfig(NoiseConfig):
    """DDPG reads no critic count, delay or smoothing: one critic, an actor step every update."""


class DDPG(Deterministic):
    name = "ddpg"
    config = DDPGConfig
    loss = "losses:DDPGLoss"
    torchrl_loss = "torchrl.objectives:DDPGLoss"
    # a target actor, as the paper has (TorchRL's DDPGLoss bootstraps from the online one)
    paper_settings = {"delay_actor": True}


register(DDPG())
