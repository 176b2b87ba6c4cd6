"""The soak benchmark, small: a run against the mixed-fault VLM with a worker killed mid-run loses nothing."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

# the per-test cap is setup.cfg's `timeout = 600` (under 35 s in the last CI): no mark of its own, which would win
# over `--timeout`
pytestmark = [pytest.mark.sim, pytest.mark.vlm, pytest.mark.slow]


def _soak_module():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "soak.py"
    spec = importlib.util.spec_from_file_location("soak", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_small_soak_keeps_one_record_per_episode_through_worker_kills(tmp_path):
    res = _soak_module().soak(episodes=5, out=str(tmp_path / "soak"), workers=2, kill_every=2, sample_every=1, warmup=1)
    assert res["records_equal_episodes"], res  # one record per episode, no duplicate
    assert len(res["kills"]) >= 1 and res["errors_from_kills"] >= 1  # a worker was killed inside an episode
    assert res["error_records"] == res["errors_from_kills"] and res["other_errors"] == []
    assert res["faults"] and res["vlm_requests"] > 0  # the VLM's faults were met and counted
    g = res["growth"]
    assert g["driver_fds"][1] <= g["driver_fds"][0] + 4  # the replaced workers' pipes are closed
