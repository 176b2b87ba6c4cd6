"""The task registry (eve_gym/tasks/registry.py): every task found by name without the simulator.

A fresh interpreter that imports only the registry knows every task that the simulator side knows
and has not imported torch, mani_skill or sapien; the entry points the adapters hold resolve to the
simulator-side functions; the light SimplerEnv-style constants match the scenes built from them.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from eve_gym.tasks import registry
from eve_gym.tasks.registry import TASKS, EntryPoint, get_task, load

HEAVY = ("torch", "mani_skill", "sapien")


def _fresh(code: str) -> dict:
    """Runs ``code`` in a fresh interpreter; it prints one JSON line, returned."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


_LIST = (
    "import json, sys; {imports}; from eve_gym.tasks.registry import TASKS; "
    "print(json.dumps({{'tasks': sorted(TASKS), 'heavy': [m for m in {heavy} if m in sys.modules]}}))"
)


def test_the_registry_imports_no_simulator_and_knows_every_task():
    import eve_gym.tasks.adapters  # noqa: F401  the simulator side: registers eve_gym's envs

    got = _fresh(_LIST.format(imports="import eve_gym.tasks.registry", heavy=HEAVY))
    assert got["heavy"] == []
    assert got["tasks"] == sorted(TASKS)  # importing the simulator side registered no further task
    assert {
        "PickCube-v1",
        "OpenDrawer-v1",
        "FetchPick-v1",
        "PutCubeOnPlatePixels-v1",
        "PickSubtaskTrain-v0",
        "PutCarrotOnPlateInScene-v1",
    } <= set(TASKS)


def test_the_package_and_the_light_constants_import_no_simulator():
    got = _fresh(
        "import json, sys; from eve_gym.tasks import get_task, TASKS; get_task('PickCube-v1@qpos0.1+size1.5'); "
        f"print(json.dumps([m for m in {HEAVY} if m in sys.modules]))"
    )
    assert got == []
    only = _fresh(
        "import json, sys; import eve_gym.tasks.simpler_ids; "
        "print(json.dumps([m for m in ('numpy', 'eve_gym.tasks.registry') if m in sys.modules]))"
    )
    assert only == []


def test_preflight_reads_tasks_without_the_simulator():
    """check_tasks (a size shift included) and task_fields (a pixel task) build nothing and import no
    ManiSkill (they imported it before the registry: task_fields read ManiSkill's REGISTERED_ENVS)."""
    got = _fresh(
        "import json, sys; from eve_gym.eval.config import EvalConfig; from eve_gym.eval.preflight import "
        "check_tasks; from eve_gym.policies.fields import task_fields; "
        "check_tasks(EvalConfig(tasks=('PickCube-v1@size1.5', 'PutCubeOnPlatePixels-v1'))); "
        "f = task_fields('PutCubeOnPlatePixels-v1'); "
        "print(json.dumps({'heavy': [m for m in ('mani_skill', 'sapien') if m in sys.modules], "
        "'image': list(f.layout.image_shape), 'camera': f.layout.camera}))"
    )
    assert got == {"heavy": [], "image": [64, 64, 3], "camera": "policy_camera"}


def test_every_task_resolves_whatever_is_imported_first():
    first = "import eve_gym.tasks.simpler_scene, eve_gym.tasks.external, eve_gym.tasks.fetch_home, eve_gym.tasks.drawer"
    got = _fresh(_LIST.format(imports=first, heavy=HEAVY))
    assert got["tasks"] == sorted(TASKS)


def test_entry_points_resolve_to_the_simulator_side_functions():
    from eve_gym.tasks.fetch_oracle import fetch_extra_state, fetch_oracle
    from eve_gym.tasks.signals import EventSignals

    fetch = TASKS["FetchPick-v1"]
    assert fetch.oracle == EntryPoint("eve_gym.tasks.fetch_oracle:fetch_oracle")
    assert load(fetch.oracle.entry_point) is fetch_oracle
    assert load(fetch.extra_state.entry_point) is fetch_extra_state
    for task in TASKS.values():
        for fn in (task.oracle, task.extra_state):
            if isinstance(fn, EntryPoint):
                assert callable(load(fn.entry_point)), fn
        assert isinstance(task.signals(), EventSignals)
    with pytest.raises(ValueError, match="module:attr"):
        load("eve_gym.tasks.fetch_oracle")


def test_gym_tasks_resolve_through_the_registry():
    from eve_gym.tasks.gym_tasks import GYM_TASKS, get_gym_task, is_gym_task

    assert set(registry.GYM_TASK_IDS) == set(GYM_TASKS)
    assert is_gym_task is registry.is_gym_task
    task, shift = get_task("Pendulum-v1@mass1.5")
    assert task is GYM_TASKS["Pendulum-v1"] and (task, shift) == get_gym_task("Pendulum-v1@mass1.5")


def test_light_simpler_constants_match_the_scenes():
    from mani_skill.utils.registration import REGISTERED_ENVS

    from eve_gym.tasks import simpler_ids
    from eve_gym.tasks.simpler_scene import _CLASSES

    assert tuple(_CLASSES) == simpler_ids.SIMPLER_IDS
    for env_id, cls in _CLASSES.items():
        assert cls.instruction == simpler_ids.INSTRUCTIONS[env_id] == TASKS[env_id].instruction
        assert cls.clearance == simpler_ids.CLEARANCE[env_id]
        pix = REGISTERED_ENVS[simpler_ids.pixel_id(env_id)]
        assert pix.cls.flat_pixels and not cls.flat_pixels
        assert TASKS[simpler_ids.pixel_id(env_id)].instruction == cls.instruction
    # every flat-pixel env eve_gym registers is a PIXEL_IDS task (policies/fields.task_fields reads the ids)
    flat = {i for i, s in REGISTERED_ENVS.items() if getattr(s.cls, "flat_pixels", False) and i in TASKS}
    assert flat == set(simpler_ids.PIXEL_IDS)


def test_shift_parsing_lives_in_the_registry_and_the_shifts_module_builds_it():
    from eve_gym.tasks import shifts

    assert shifts.parse_shift is registry.parse_shift and shifts.env_kwargs is registry.env_kwargs
    assert shifts.sized_env_id("PushCube-v1", 1.5) == registry.sized_id("PushCube-v1", 1.5) == "PushCube-size1.5-v1"
    with pytest.raises(ValueError, match="size<s> is supported on"):
        registry.sized_id("StackCube-v1", 2.0)
    assert registry.env_kwargs(registry.parse_shift("qpos0.1+light0.5+mass2")) == {
        "robot_init_qpos_noise": 0.1,
        "visual_variants": {"light": 0.5},
    }


def test_make_task_env_is_the_simulator_sides():
    import eve_gym.tasks
    from eve_gym.tasks import adapters

    assert eve_gym.tasks.make_task_env is adapters.make_task_env
    assert adapters.get_task is get_task and adapters.TASKS is TASKS
    with pytest.raises(AttributeError):
        eve_gym.tasks.no_such_name  # noqa: B018


def test_a_gymnasium_task_is_made_and_stepped_without_the_simulator():
    """A Pendulum task with every gym-side shift (mass, action noise, delay) builds, resets and steps in a fresh
    interpreter that never imports ManiSkill or SAPIEN: the actuation shift lives in tasks/perturbation.py."""
    got = _fresh(
        "import json, sys, torch; from eve_gym.tasks.gym_tasks import make_gym_task_env; "
        "task, env = make_gym_task_env('Pendulum-v1@mass1.5+anoise0.1+delay1', max_episode_steps=3); "
        "obs, _ = env.reset(seed=0); obs, r, term, trunc, info = env.step(torch.zeros(1, 1)); "
        "print(json.dumps({'heavy': [m for m in ('mani_skill', 'sapien') if m in sys.modules], "
        "'obs': list(obs.shape), 'wrapper': type(env).__name__}))"
    )
    assert got == {"heavy": [], "obs": [1, 3], "wrapper": "ActionPerturbation"}
