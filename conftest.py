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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if isinstance(item, pytest.DoctestItem) and item.name in SIM_DOCTESTS:
            item.add_marker(pytest.mark.sim)
