"""The oracle Pivot gated on the nominal chunk (``pivot_margin_m``): speaks only for a clearly better plan."""
from __future__ import annotations

import numpy as np
import pytest

from eve_gym.verifiers.base import VerifierInput, verify
from eve_gym.verifiers.oracle import OracleVerifier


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
