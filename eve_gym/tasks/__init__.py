"""eve_gym tasks: adapters (instructions, goals, cameras, horizons), shift variants, offline tasks.

Tasks are addressed as ``"<env id>[@<shift>]"`` (``"PickCube-v1@table-0.05+mass10"``; the shift
kinds are in :mod:`eve_gym.tasks.shifts`); :func:`make_task_env` builds one for a controller.
Importing this package registers the offline articulated tasks ``OpenDrawer-v1`` and
``CloseDrawer-v1`` (built from primitive shapes, no asset download).
"""
from eve_gym.tasks import (
    drawer,  # noqa: F401  (registers OpenDrawer-v1, CloseDrawer-v1)
    external,  # noqa: F401,E402  (MS-HAB and SimplerEnv adapters)
    fetch_home,  # noqa: F401  (registers FetchPick-v1, FetchPlace-v1, FetchOpen-v1, FetchClose-v1)
    simpler_scene,  # noqa: F401  (registers PutCubeOnPlate-v1, PutSphereInBasket-v1, StackGreenOnYellow-v1)
)
from eve_gym.tasks.adapters import TASKS, TaskAdapter, get_task, make_task_env, register_task

__all__ = ["TASKS", "TaskAdapter", "get_task", "make_task_env", "register_task"]
