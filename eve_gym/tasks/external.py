"""Adapters for the real MS-HAB subtask envs and ManiSkill3's SimplerEnv (Bridge) ports.

They need downloads that this project cannot make (ReplicaCAD / ReplicaCADRearrange / YCB for
MS-HAB through the ``mshab`` package; ``bridge_v2_real2sim`` for SimplerEnv). Where those are
installed the adapters build the envs with the same ``build_env`` as the offline tasks and the
steered stack needs no change (camera, instruction and subtask come from the adapter); where they
are not, building raises an error that names what is missing.

MS-HAB envs are Fetch mobile manipulators (13-D ``pd_joint_delta_pos``; the gripper is dim 7);
use :class:`~eve_gym.verifiers.primitive.PrimitiveVerifier` with ``style="mobile"`` for their
base/gripper primitives.
"""
from __future__ import annotations

import importlib.util

from eve_gym.sim import MissingAssetError, build_env
from eve_gym.tasks.registry import MSHAB_IDS, SIMPLER_ENV_IDS, TASKS

__all__ = ["MSHAB_TASKS", "SIMPLER_TASKS", "make_external_env"]

MSHAB_TASKS = {i: TASKS[i] for i in MSHAB_IDS}
SIMPLER_TASKS = {i: TASKS[i] for i in SIMPLER_ENV_IDS}
"""Their adapters are registered by :mod:`eve_gym.tasks.registry` (no simulator import)."""


def make_external_env(env_id: str, **kwargs):
    """Builds an MS-HAB or SimplerEnv env, or raises an error naming the missing package or asset.

    Raises:
        ModuleNotFoundError: MS-HAB envs without the ``mshab`` package (the message names the assets).
        MissingAssetError: SimplerEnv envs without ``bridge_v2_real2sim``.
    """
    if env_id in MSHAB_TASKS:
        if importlib.util.find_spec("mshab") is None:
            raise ModuleNotFoundError(
                f"{env_id} needs the `mshab` package (arth-shukla/mshab, which registers the MS-HAB envs) and the "
                "ManiSkill assets `ycb`, `ReplicaCAD` and `ReplicaCADRearrange` (task plans and spawn data); none "
                "can be downloaded here. Install them where a network is available.")
        import mshab.envs  # noqa: F401, PLC0415  optional package: mshab (ManiSkill-HAB); (registers the subtask envs)
    elif env_id not in SIMPLER_TASKS:
        raise KeyError(f"{env_id!r} is not an external task; known: {sorted(MSHAB_TASKS) + sorted(SIMPLER_TASKS)}")
    task = MSHAB_TASKS.get(env_id) or SIMPLER_TASKS[env_id]
    kwargs.setdefault("max_episode_steps", task.horizon)
    return build_env(env_id, **kwargs)


__all__ += ["MissingAssetError"]
