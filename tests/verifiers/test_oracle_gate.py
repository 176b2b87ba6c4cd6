"""The oracle Pivot gated on the nominal chunk (``pivot_margin_m``): speaks only for a clearly better plan."""
from __future__ import annotations

import numpy as np
import pytest

from eve_gym.verifiers.base import VerifierInput, verify
from eve_gym.verifiers.oracle import OracleVerifier
from tests.helpers import translation_mapper


def _inp(end_z: list[float]) -> VerifierInput:
    """Candidates whose decoded paths end at heights ``end_z`` (candidate 0 = nominal)."""
    paths = np.stack([np.linspace([0, 0, 0], [0, 0, z], 5) for z in end_z])
    return VerifierInput("", {}, {}, np.zeros(7), "pd_ee_delta_pos", -np.ones(4), np.ones(4),
                         candidates=np.zeros((len(end_z), 4, 4), np.float32), paths=paths, state={})


def _target(state):
    return np.array([0.0, 0.0, 0.1]), None, "carry"


@pytest.mark.parametrize("margin, nominal_z, abstains", [
    (0.0, 0.1, False),     # ungated: always picks a drawn path, even when the nominal is perfect
    (0.005, 0.1, True),    # the nominal reaches the waypoint: nothing beats it by 5 mm
    (0.005, -0.1, False),  # the nominal goes the wrong way: a drawn path beats it by far
])
def test_gate_keeps_the_nominal_unless_a_drawn_path_is_clearly_better(margin, nominal_z, abstains):
    inp = _inp([nominal_z, 0.1, 0.05])
    out = verify(OracleVerifier("pivot", target_fn=_target, num_paths=2, pivot_margin_m=margin), inp)
    assert out.abstained is abstains
    if not abstains:
        assert out.choice in (1, 2) or (margin == 0.0 and out.choice == 0)


def test_gate_rejects_a_negative_margin():
    with pytest.raises(ValueError, match="pivot_margin_m"):
        OracleVerifier("pivot", target_fn=_target, pivot_margin_m=-0.01)


# ---------------------------------------------------------------------- the Primitive against the nominal chunk
EXTR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.5], [1.0, 0.0, 0.0, 0.6]])  # looks along +x: right = -y


def _prim_inp(nominal_end: list[float]) -> VerifierInput:
    """TCP at the origin, the waypoint 15 cm to the camera's left (+y); the nominal path ends at ``nominal_end``
    after the 4 executed rows (the Pivot's decoded paths, candidate 0 = nominal)."""
    paths = np.linspace([0.0, 0.0, 0.0], nominal_end, 5)[None]
    return VerifierInput("", {}, {"base_camera": {"intrinsic_cv": np.eye(3), "extrinsic_cv": EXTR}},
                         np.array([0, 0, 0, 1, 0, 0, 0.0]), "pd_ee_delta_pos", -np.ones(4), np.ones(4),
                         candidates=np.zeros((1, 4, 4), np.float32), paths=paths, state={"gripper_open": True},
                         primitive_mapper=translation_mapper,
                         meta={"chunk_size": 4, "action_offset": 0, "n_action_steps": 4})


def _left(state):
    return np.array([0.0, 0.15, 0.0]), 1.0, "pre-grasp"


@pytest.mark.parametrize("baseline, nominal_end, label", [
    ("stay", [0.0, 0.15, 0.0], "Nudge Left"),    # judged against standing still: brakes a policy that gets there
    ("nominal", [0.0, 0.15, 0.0], None),          # the nominal chunk reaches the waypoint: abstain
    ("nominal", [0.0, 0.14, 0.0], None),          # 1 cm short, a 5 cm nudge is 10 cm short: abstain
    ("nominal", [0.0, 0.0, 0.0], "Nudge Left"),   # the policy stands still: the nudge helps, as before
    ("nominal", [0.0, -0.1, 0.0], "Nudge Left"),  # the policy goes the wrong way: nudge back
])
def test_primitive_against_the_nominal_chunk_nudges_only_where_the_policy_falls_short(baseline, nominal_end, label):
    v = OracleVerifier("primitive", target_fn=_left, magnitude_m=0.05, primitive_baseline=baseline)
    out = verify(v, _prim_inp(nominal_end))
    assert (None if out.abstained else out.choice_label) == label
    if label is not None:  # the reference is the nudge itself: +y (the camera's left) over the executed rows
        assert out.trajectory[:, 1].sum() == pytest.approx(0.05)


def test_primitive_against_the_nominal_chunk_needs_the_decoded_paths():
    inp = _prim_inp([0.0, 0.0, 0.0])
    inp.paths = None
    out = verify(OracleVerifier("primitive", target_fn=_left, primitive_baseline="nominal"), inp)
    assert out.abstained and out.parse_status == "error" and "decoded paths" in out.error


def test_primitive_baseline_is_checked_and_reaches_the_oracle_from_the_arm():
    from eve_gym.eval.build import arm_verifiers
    from eve_gym.eval.config import ArmConfig, EvalConfig
    from eve_gym.eval.presets import ARMS
    from eve_gym.tasks import TASKS

    with pytest.raises(ValueError, match="primitive_baseline"):
        OracleVerifier("primitive", target_fn=_left, primitive_baseline="policy")
    with pytest.raises(ValueError, match="`oracle_primitive_baseline` must be 'stay' or 'nominal'"):
        ArmConfig("x", verifiers=("primitive",), weights=(0.0, 1.0), oracle_primitive_baseline="policy")
    arm = ARMS["ensemble_nominal"]
    assert (arm.verifiers, arm.min_gap, arm.hold) == (ARMS["ensemble"].verifiers, 1, 1)
    vs, _ = arm_verifiers(arm, EvalConfig(tasks=("PickCube-v1",), arms=(arm,)), TASKS["PickCube-v1"], 0)
    assert {v.name: v.primitive_baseline for v in vs}["oracle-primitive"] == "nominal"
    vs, _ = arm_verifiers(ARMS["ensemble"], EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["ensemble"],)),
                          TASKS["PickCube-v1"], 0)
    assert {v.primitive_baseline for v in vs} == {"stay"}  # the committed arm is unchanged
