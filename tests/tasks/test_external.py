"""MS-HAB and SimplerEnv adapters: a clear error naming what is missing, never ManiSkill's prompt."""
from __future__ import annotations

import pytest

from eve_gym.envs import MissingAssetError
from eve_gym.tasks import TASKS
from eve_gym.tasks.external import MSHAB_TASKS, SIMPLER_TASKS, make_external_env


def test_external_tasks_are_registered_with_instructions_and_horizons():
    for name in (*MSHAB_TASKS, *SIMPLER_TASKS):
        assert name in TASKS and TASKS[name].instruction and TASKS[name].horizon > 0


def test_mshab_without_package_names_the_package_and_assets():
    try:
        import mshab  # noqa: F401
    except ModuleNotFoundError:
        with pytest.raises(ModuleNotFoundError, match="mshab.*ReplicaCAD"):
            make_external_env("PickSubtaskTrain-v0")
    else:  # pragma: no cover - only where MS-HAB is installed
        env = make_external_env("PickSubtaskTrain-v0")
        env.close()


@pytest.mark.sim
def test_simpler_env_without_assets_names_the_asset():
    with pytest.raises(MissingAssetError, match="bridge_v2_real2sim"):
        make_external_env("PutCarrotOnPlateInScene-v1")
