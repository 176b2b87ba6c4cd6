"""``make_env``: build a ManiSkill3 env by id, ManiSkill's own or one of eve_gym's tasks, on the CPU.

:func:`make_env` registers eve_gym's task variants (``OpenDrawer-v1``, the Fetch and SimplerEnv-style
scenes, sized objects: it imports :mod:`eve_gym.tasks`) and builds with :func:`eve_gym.sim.build_env`,
which turns the two failures of a bare SAPIEN/ManiSkill set-up into messages that name the fix
(:class:`RenderingUnavailableError`, :class:`MissingAssetError`).
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym

from eve_gym.sim import VULKAN_FIX, MissingAssetError, RenderingUnavailableError, build_env, state_layout

__all__ = ["VULKAN_FIX", "MissingAssetError", "RenderingUnavailableError", "make_env", "state_layout"]


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """:func:`eve_gym.sim.build_env` (same arguments) after registering eve_gym's tasks.

    Raises:
        RenderingUnavailableError, MissingAssetError: with the fix in the message.
    """
    import eve_gym.tasks  # noqa: F401  (registers eve_gym's task variants)

    return build_env(env_id, **kwargs)
