"""What the workers act with: the learner's actor weights in a CPU exploration policy, versioned.

The learner trains ``loss.actor_network_params`` in place, on its device. A ``WeightPublisher``
copies them into the CPU policy the workers run and tags it with the publication's number:
every frame then carries the version of the weights that acted (``PolicyVersion``), and the
policy lag is the learner's version less the frames' tags.
"""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from collectors.exploration import VERSION_KEY, PolicyVersion


def load_actor(actor: nn.Module, actor_params: TensorDictBase) -> None:
    """Copy the trained actor's weights (on any device) into ``actor``, a CPU copy of the same network."""
    TensorDict.from_module(actor).data.update_(actor_params.data.cpu())


class WeightPublisher:
    """The workers' policy and the version of the weights in it.

    Args:
        actor_params: the learner's live actor parameters (``loss.actor_network_params``).
        policy: the CPU exploration policy the workers run (``module[0]`` is its actor), a copy
            that shares no memory with the learner; it is loaded with the current weights here.
        version: publications so far, a resumed run's count.
    """

    def __init__(self, actor_params: TensorDictBase, policy: TensorDictModuleBase, version: int = 0):
        self.actor_params, self.policy, self.version = actor_params, policy, version
        load_actor(policy.module[0], actor_params)

    def publish(self) -> TensorDict:
        """Copy the current weights into the policy under the next version; returns the policy's
        weights and tag, as they are pushed to the workers."""
        self.version += 1
        load_actor(self.policy.module[0], self.actor_params)
        for module in self.policy.modules():
            if isinstance(module, PolicyVersion):
                module.version.fill_(self.version)
        return TensorDict.from_module(self.policy).data

    def load_into(self, actor: nn.Module) -> None:
        """The current weights into another copy of the actor (the evaluation's), unpublished."""
        load_actor(actor, self.actor_params)


def policy_lag(frames: TensorDictBase, version: int) -> float:
    """How many publications behind ``version`` the policies that acted in ``frames`` were, on
    average: for fresh frames, the workers' staleness; for a sampled batch, the data's age."""
    return float(version - frames.get(VERSION_KEY).double().mean())
