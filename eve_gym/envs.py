"""``make_env``: build a ManiSkill3 env by id, ManiSkill's own or one of eve_gym's tasks, B envs at once.

:func:`make_env` registers eve_gym's task variants (``OpenDrawer-v1``, the Fetch and SimplerEnv-style
scenes, sized objects: it imports :mod:`eve_gym.tasks.adapters`) and builds with :func:`eve_gym.sim.build_env`,
which turns the two failures of a bare SAPIEN/ManiSkill set-up into messages that name the fix
(:class:`RenderingUnavailableError`, :class:`MissingAssetError`). ``num_envs=B`` gives one batched
env: B CPU envs as a :class:`~eve_gym.vector.CPUVectorEnv`, or with ``sim_backend="gpu"`` ManiSkill's
batched GPU env (needs CUDA; refused with one line otherwise, before anything is built).

Example (not run: it builds SAPIEN scenes)::

    env = make_env("PickCube-v1", control_mode="pd_ee_delta_pos", num_envs=4, max_episode_steps=50)
    obs, info = env.reset(seed=[1000, 1001, 1002, 1003])     # obs (4, D); one seed per env
    obs, info = env.reset(seed=[1004], options={"env_idx": [2]})  # env 2 alone, next episode's seed
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym

import eve_gym.tasks.adapters  # noqa: F401  (registers eve_gym's envs)
from eve_gym.sim import VULKAN_FIX, MissingAssetError, RenderingUnavailableError, build_env, state_layout

__all__ = ["VULKAN_FIX", "MissingAssetError", "RenderingUnavailableError", "make_env", "state_layout"]


def make_env(env_id: str, *, num_envs: int = 1, sim_backend: str = "cpu", **kwargs: Any) -> gym.Env:
    """:func:`eve_gym.sim.build_env` (same arguments) after registering eve_gym's tasks.

    Raises:
        RenderingUnavailableError, MissingAssetError: with the fix in the message.
        ValueError: ``sim_backend="gpu"`` without CUDA, a bad ``num_envs`` (:func:`~eve_gym.sim.check_backend`,
            before anything is built).
    """
    return build_env(env_id, num_envs=num_envs, sim_backend=sim_backend, **kwargs)
