"""The per-intervention diagnosis log reaches the episode records on a real ManiSkill3 env."""

from __future__ import annotations

import pytest

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS
from eve_gym.runs import validate_record

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def test_steered_records_carry_phase_choices_and_distance_and_base_records_are_unchanged():
    from eve_gym.eval.runner import ArmRuntime, run_episode

    cfg = EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["base"], ARMS["always"]), episodes=1, num_candidates=4,
                     audit=False, sampling=("temperature=1.5",))
    recs = {}
    for arm in cfg.arms:
        rt = ArmRuntime("PickCube-v1", arm, cfg, None)
        assert rt.policy.sampling.temperature == 1.5
        try:
            recs[arm.name] = run_episode(rt, 0)
        finally:
            rt.close()
    for r in recs.values():
        assert r["error"] is None, r["error"]
        validate_record(r)
    assert "interventions" not in recs["base"]["extra"]  # the base arm's record format is as before
    log = recs["always"]["extra"]["interventions"]
    assert len(log) == recs["always"]["verifier_calls"] // 2 and [e["replan"] for e in log] == list(range(len(log)))
    assert {e["phase"] for e in log} <= {"pre-grasp", "descend", "close", "carry"}
    assert log[0]["phase"] == "pre-grasp"
    assert set(log[0]["choice"]) == {"oracle-pivot", "oracle-primitive"}
    with_ref = [e for e in log if e["reference"]]
    assert with_ref and all(e["z_nominal"] >= 0 for e in with_ref)
