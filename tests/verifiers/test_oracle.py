"""OracleVerifier: phase-aware choices from privileged state, error rate, and naming."""
from __future__ import annotations

import numpy as np
import pytest

from eve_gym.tasks.adapters import TASKS
from eve_gym.verifiers.base import VerifierInput, verify
from eve_gym.verifiers.oracle import OracleVerifier, pivot_costs
from tests.helpers import translation_mapper

EXTR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.5], [1.0, 0.0, 0.0, 0.6]])  # looks along +x


def _inp(paths, state, tcp=(0.0, 0.0, 0.2), mapper=None):
    k = len(paths)
    cands = np.zeros((k, 4, 4), np.float32)
    cands[..., -1] = 1.0  # gripper open
    return VerifierInput("pick", {}, {"base_camera": {"intrinsic_cv": np.eye(3), "extrinsic_cv": EXTR}},
                         np.array([*tcp, 1, 0, 0, 0.0]), "pd_ee_delta_pos", -np.ones(4), np.ones(4),
                         candidates=cands, paths=np.asarray(paths, np.float32), state=state,
                         primitive_mapper=mapper, meta={"chunk_size": 4, "action_offset": 0})


STATE = {"tcp": np.array([0.0, 0.0, 0.2]), "obj": np.array([0.1, 0.0, 0.02]), "goal": np.array([0.1, 0.0, 0.3]),
         "is_grasped": False, "half_size": 0.02, "gripper_open": True}


def test_pick_phase_machine_walks_pre_grasp_descend_close_carry():
    oracle = TASKS["PickCube-v1"].oracle
    assert oracle(STATE)[2] == "pre-grasp"
    above = dict(STATE, tcp=np.array([0.1, 0.0, 0.08]))
    assert oracle(above)[2] == "descend"
    at = dict(STATE, tcp=np.array([0.1, 0.0, 0.02]))
    assert oracle(at)[1:] == (-1.0, "close")
    held = dict(STATE, is_grasped=True)
    target, grip, phase = oracle(held)
    assert phase == "carry" and grip == -1.0 and np.allclose(target, STATE["goal"])


def test_oracle_pivot_picks_the_path_toward_the_pre_grasp_pose():
    pre_grasp = STATE["obj"] + [0, 0, 0.05]
    good = np.linspace(STATE["tcp"], pre_grasp, 5)
    bad = np.linspace(STATE["tcp"], [-0.2, 0.0, 0.4], 5)
    still = np.repeat(STATE["tcp"][None], 5, 0)
    out = verify(OracleVerifier("pivot", target_fn=TASKS["PickCube-v1"].oracle, num_paths=3),
                 _inp([bad, good, still], STATE))
    assert out.verifier == "oracle-pivot" and out.choice == 1 and "oracle" in out.reasoning


def test_pivot_costs_penalise_sweeping_through_the_object_before_the_grasp():
    obj = np.array([0.1, 0.0, 0.02])
    high = np.linspace([0.0, 0.0, 0.1], [0.1, 0.0, 0.07], 5)
    low = np.linspace([0.0, 0.0, 0.02], [0.1, 0.0, 0.07], 5)
    c = pivot_costs(np.stack([high, low]), None, obj + [0, 0, 0.05], None, "pre-grasp", {"obj": obj})
    assert c[0] < c[1]


def test_oracle_primitive_nudges_toward_the_waypoint_and_abstains_when_nothing_helps():
    v = OracleVerifier("primitive", target_fn=TASKS["PickCube-v1"].oracle, magnitude_m=0.05)
    held = dict(STATE, is_grasped=True, gripper_open=False)
    out = verify(v, _inp([np.zeros((5, 3))], held, tcp=(0.1, 0.0, 0.2), mapper=translation_mapper))
    assert out.choice_label == "Nudge Up" and out.mask is not None and out.trajectory[:, 2].sum() > 0
    at_goal = dict(held, tcp=STATE["goal"].copy())
    out = verify(v, _inp([np.zeros((5, 3))], at_goal, tcp=tuple(STATE["goal"]), mapper=translation_mapper))
    assert out.abstained and out.parse_status == "abstain"


def test_oracle_error_rate_one_answers_at_random():
    pre = STATE["obj"] + [0, 0, 0.05]
    paths = [np.linspace(STATE["tcp"], pre, 5)] + [np.linspace(STATE["tcp"], [-1, -1, 1.0], 5)] * 4
    v = OracleVerifier("pivot", target_fn=TASKS["PickCube-v1"].oracle, num_paths=5, error_rate=1.0, seed=0)
    picks = {verify(v, _inp(paths, STATE)).choice for _ in range(30)}
    assert len(picks) > 2


@pytest.mark.parametrize("kwargs, match", [({"mode": "vlm"}, "mode"),
                                           ({"mode": "pivot", "error_rate": 2.0}, "error_rate")])
def test_oracle_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OracleVerifier(target_fn=lambda s: None, **kwargs)


def test_oracle_without_state_abstains_with_an_error():
    out = verify(OracleVerifier("pivot", target_fn=TASKS["PickCube-v1"].oracle), _inp([np.zeros((5, 3))], {}))
    assert out.abstained and out.parse_status == "error" and "oracle" in out.error
