"""CrossQ (Bhatt et al. 2024) as an algorithm of the user's own: TorchRL's ``CrossQLoss``, SAC's
tanh-normal actor and batch-renormalized critics with no target networks. This module and its
``register`` line are all it takes; nothing else in offpolicy names it."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.algos import register
from pipeline.algos.sac import SAC, SACConfig
from pipeline.fields import doc


@dataclass
class CrossQConfig(SACConfig):
    critic_width: int = doc("hidden units per critic layer (the paper's critics are wider than the actor)", 128)

    POSITIVE = SACConfig.POSITIVE + ("critic_width",)


class CrossQ(SAC):
    name = "crossq"
    config = CrossQConfig
    loss = "torchrl.objectives:CrossQLoss"
    benchmarked = False

    def networks(self, a: CrossQConfig, info):
        from torch import nn
        from torchrl.modules import BatchRenorm1d, ValueOperator

        from losses.networks import StateAction

        inputs, width = info.obs_dim + info.action_spec.shape[-1], a.critic_width
        layers = [BatchRenorm1d(inputs)]
        for i in range(a.depth):
            layers += [nn.Linear(inputs if i == 0 else width, width), nn.ReLU(), BatchRenorm1d(width)]
        critic = ValueOperator(StateAction(nn.Sequential(*layers, nn.Linear(width, 1))), in_keys=["observation", "action"])
        return self.actor(a, info), critic, None


register(CrossQ())
