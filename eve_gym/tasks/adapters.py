"""Building a task's env: :func:`make_task_env`, and the registration of eve_gym's envs.

The adapters themselves (:class:`TaskAdapter`, :data:`TASKS`, :func:`get_task`, :func:`register_task`)
live in :mod:`eve_gym.tasks.registry`, which imports no simulator; they are re-exported here.
Importing this module registers eve_gym's ManiSkill envs with Gymnasium: the offline articulated
tasks (:mod:`~eve_gym.tasks.drawer`), the Fetch home subtasks (:mod:`~eve_gym.tasks.fetch_home`),
the SimplerEnv-style scenes (:mod:`~eve_gym.tasks.simpler_scene`); the sized objects of ``size<s>``
shifts are registered when first built (:func:`~eve_gym.tasks.shifts.sized_env_id`).
"""

from __future__ import annotations

from typing import Any

from eve_gym.sim import build_env
from eve_gym.tasks import (
    drawer,  # noqa: F401  (registers OpenDrawer-v1, CloseDrawer-v1)
    external,  # noqa: F401  (MS-HAB and SimplerEnv adapters)
    fetch_home,  # noqa: F401  (registers FetchPick-v1, FetchPlace-v1, FetchOpen-v1, FetchClose-v1)
    simpler_scene,  # noqa: F401  (registers PutCubeOnPlate-v1, PutSphereInBasket-v1, StackGreenOnYellow-v1, ...)
)
from eve_gym.tasks.gym_tasks import make_gym_task_env
from eve_gym.tasks.registry import TASKS, TaskAdapter, _pick_then, get_task, is_gym_task, register_task
from eve_gym.tasks.shifts import apply_shift, env_kwargs, sized_env_id

__all__ = ["TASKS", "TaskAdapter", "_pick_then", "get_task", "make_task_env", "register_task"]


def make_task_env(name: str, control_mode: str, **kwargs) -> tuple[TaskAdapter, Any]:
    """Builds ``"<env id>[@<shift>]"`` for a controller: the task's horizon and kwargs, the shift's
    kwargs and wrappers. ``kwargs`` go to :func:`eve_gym.sim.build_env` (``render_mode``,
    ``sensor_size``, ``max_episode_steps`` to replace the task's horizon, ...). Returns ``(task, env)``."""
    if is_gym_task(name):  # a plain Gymnasium env as a BatchedEnv; ManiSkill-only kwargs are ignored
        return make_gym_task_env(name, max_episode_steps=kwargs.get("max_episode_steps"))  # type: ignore[return-value]
    task, shift = get_task(name)
    shift_name = name.partition("@")[2]
    env_id = sized_env_id(task.env_id, shift["object_scale"]) if "object_scale" in shift else task.env_id
    horizon = kwargs.pop("max_episode_steps", None) or task.horizon
    shift_kwargs = env_kwargs(shift)
    try:
        env = build_env(
            env_id,
            control_mode=control_mode,
            max_episode_steps=horizon,
            **{**task.env_kwargs, **shift_kwargs, **kwargs},
        )
    except TypeError as e:  # a shift token whose env kwarg this env does not take (basexy on a Panda task, ...)
        refused = [k for k in shift_kwargs if f"unexpected keyword argument '{k}'" in str(e)]
        if not refused:  # some other TypeError: not the shift's doing
            raise
        raise ValueError(
            f"shift {shift_name!r} does not apply to {env_id} (its env kwargs {refused} are not accepted: {e})"
        ) from None
    return task, apply_shift(env, shift, task)
