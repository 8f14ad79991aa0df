"""The learning math: network builders and the DDPG / TD3 / SAC loss objects (TorchRL LossModules)."""

from losses.common import BatchError
from losses.deterministic import DDPGLoss, TD3Loss
from losses.networks import DeterministicPolicy, make_deterministic_actor, make_qvalue, make_tanh_normal_actor, make_value, mlp
from losses.sac import SACLoss

__all__ = [
    "BatchError",
    "DDPGLoss",
    "DeterministicPolicy",
    "SACLoss",
    "TD3Loss",
    "make_deterministic_actor",
    "make_qvalue",
    "make_tanh_normal_actor",
    "make_value",
    "mlp",
]
