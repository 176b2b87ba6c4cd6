"""Every named preset resolves: its tasks parse (task and shift), its arms are valid, its budget is set."""
from __future__ import annotations

import pytest

from eve_gym.eval.presets import ARMS, PRESETS, get_preset
from eve_gym.tasks import get_task


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_tasks_and_arms_resolve(name):
    cfg = get_preset(name)
    assert cfg.tasks and cfg.arms and cfg.episodes >= 1
    for t in cfg.tasks:
        task, _ = get_task(t)  # raises on an unknown task or shift token
        assert task.horizon > 0
    names = [a.name for a in cfg.arms]
    assert len(set(names)) == len(names), f"{name}: duplicate arm names {names}"
    assert names[0] == "base", f"{name}: the paired reference must come first"
    for a in cfg.arms:
        assert a.name in ARMS and ARMS[a.name] == a, f"{name}: arm {a.name!r} differs from ARMS[{a.name!r}]"


# the small presets: make demo, the CI smoke run, and the per-level sweeps (base only / base + ceiling)
SMALL = {"demo", "smoke", "shifts", "ceilings"}


def test_paired_presets_meet_the_75_episode_minimum():
    short = {name: cfg.episodes for name, cfg in PRESETS.items() if name not in SMALL and cfg.episodes < 75}
    assert not short, f"paired presets below SimplerEnv's 75-episode minimum: {short}"


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(KeyError, match="table1"):
        get_preset("tabel1")
