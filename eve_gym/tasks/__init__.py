"""eve_gym tasks: adapters (instructions, goals, cameras, horizons), shift variants, offline tasks.

Tasks are addressed as ``"<env id>[@<shift>]"`` (``"PickCube-v1@table-0.05+mass10"``; the shift
kinds are in :mod:`eve_gym.tasks.shifts`). The registry (:data:`TASKS`, :func:`get_task`,
:func:`register_task`: :mod:`eve_gym.tasks.registry`) imports no simulator;
:func:`make_task_env` (:mod:`eve_gym.tasks.adapters`) builds a task's env for a controller, and
importing it registers eve_gym's envs (the offline articulated ``OpenDrawer-v1`` and
``CloseDrawer-v1``, the Fetch subtasks, the SimplerEnv-style scenes: built from primitive shapes,
no asset download). The public names are imported when first used, so that importing a light
module of this package (:mod:`~eve_gym.tasks.simpler_ids`) imports nothing else.
"""

__all__ = ["TASKS", "TaskAdapter", "get_task", "make_task_env", "register_task"]


def __getattr__(name: str):
    if name == "make_task_env":
        from eve_gym.tasks.adapters import make_task_env  # noqa: PLC0415  lazy public API: the registry stays light

        return make_task_env
    if name in __all__:
        from eve_gym.tasks import registry  # noqa: PLC0415  lazy public API: eve_gym.tasks.simpler_ids stays light

        return getattr(registry, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
