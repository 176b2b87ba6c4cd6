"""Repository-wide pytest hooks (tests/conftest.py holds the fixtures): loaded for every path under the root."""

from __future__ import annotations

import pytest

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


def _rank(item: pytest.Item) -> int:
    """0: a test marked slow (> ~20 s), 1: sim or vlm (an env or a server to build), 2: the rest."""
    if item.get_closest_marker("slow"):
        return 0
    return 1 if item.get_closest_marker("sim") or item.get_closest_marker("vlm") else 2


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
    # The files that hold slow tests first, then those with sim or vlm tests, then the rest; each file's tests
    # together and in their own order (its module fixtures built once). pytest-xdist hands out work in this order
    # (`--dist loadgroup`: the xdist_group groups first, then one test at a time), so the long tests start early
    # and the many short ones fill the end: the two workers finish together instead of one running a long test
    # alone at the end. A stable sort: the order within a rank is the collection order.
    rank: dict[str, int] = {}
    for item in items:
        path = item.nodeid.split("::")[0]
        rank[path] = min(rank.get(path, 2), _rank(item))
    items.sort(key=lambda item: rank[item.nodeid.split("::")[0]])
