"""MuJoCo's warnings, sent to ``logging``. A light module (gymnasium and mujoco only): the
bench's simulator processes, which start without torch, use it too."""

from __future__ import annotations

import logging

import gymnasium as gym
import mujoco

log = logging.getLogger(__name__)

#: MuJoCo 4 deprecates an attribute of gymnasium's own HalfCheetah XML, at each model load.
GYMNASIUM_ASSET_DEPRECATIONS = ("compiler attribute 'settotalmass' is deprecated",)


def gym_make(env_id: str, **kwargs) -> gym.Env:
    """``gymnasium.make``, with MuJoCo's warnings sent to ``logging``.

    MuJoCo's own handler prints each warning and appends it to a MUJOCO_LOG.TXT in the working
    directory: with MuJoCo 4, every HalfCheetah env loaded wrote the deprecation above there (8 MB
    in a day of test and bench runs). That deprecation of gymnasium's asset is logged at debug
    level only; a handler the user set stays.
    """
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)
    return gym.make(env_id, **kwargs)


def _mujoco_warning(message: str) -> None:
    """Called from MuJoCo's C code: an exception here would turn the warning into a MuJoCo error."""
    level = logging.DEBUG if message.startswith(GYMNASIUM_ASSET_DEPRECATIONS) else logging.WARNING
    log.log(level, "MuJoCo: %s", message)
