"""Repository-wide pytest hooks (tests/conftest.py holds the fixtures): loaded for every path under the root."""

from __future__ import annotations

import gc

import pytest

from eve_gym.eval.pool import preload_fork_server
from eve_gym.eval.worker import PRELOAD

#: doctests that build real ManiSkill3 envs (doctests cannot carry markers): marked `sim` here, so that
#: `make test-fast` (-m "not sim and not slow") needs no simulator or Vulkan device
SIM_DOCTESTS = frozenset(
    {
        "README.md",
        "eve_gym.robots.controller_gain.calibrate_ee_gain",
        "eve_gym.robots.controller_gain.calibrate_joint_gain",
        "eve_gym.tasks.shifts.SceneShift",
    }
)


def _shares_a_module_fixture(item: pytest.Item) -> bool:
    """``item`` uses a module-scoped fixture defined in its own file (an env, a server, a wheel built once)."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:  # a doctest
        return False
    path = item.nodeid.split("::")[0]
    return any(
        defs and defs[-1].scope == "module" and defs[-1].baseid == path for defs in info.name2fixturedefs.values()
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if isinstance(item, pytest.DoctestItem) and item.name in SIM_DOCTESTS:
            item.add_marker(pytest.mark.sim)
        # the tests of a file that share a module-scoped fixture of that file go to one xdist worker (`make test`:
        # --dist loadgroup), so that the fixture is built once per suite, not once on each worker that runs one of
        # them; a test that names its own xdist_group keeps it
        if not item.get_closest_marker("xdist_group") and _shares_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))


def pytest_collection_finish(session: pytest.Session) -> None:
    """Freeze the heap once the tests are collected (each xdist worker collects): torch, ManiSkill, sapien, diffusers
    and eve_gym are imported by then (~580k objects). ManiSkill calls ``gc.collect()`` at every reconfiguring reset
    and env close, ~0.2 s each over such a heap; frozen, these objects are out of its scans (what an evaluation
    process does for itself: ``eve_gym.eval.worker._freeze_heap``).

    Whichever test starts this process's fork server first (``eve_gym.eval.pool.EpisodePool``: one per process,
    its preload fixed when it starts), it imports the evaluation stack once, so that every later pool's workers,
    a toy pool's too, fork from it instead of importing torch and ManiSkill again."""
    gc.collect()
    gc.freeze()
    preload_fork_server(PRELOAD)
