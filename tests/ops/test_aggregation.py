"""Tests for eve_gym.ops.aggregation.aggregate: weighted, masked blending of verifier answers."""

from __future__ import annotations

import numpy as np
import pytest

from eve_gym.ops.aggregation import aggregate
from eve_gym.verifiers.base import VerifierOutput

H, A = 3, 4
PIVOT = VerifierOutput("pivot", np.full((H, A), 1.0, np.float32), choice=7, choice_label="red")
ARM_MASK = np.zeros((H, A), bool)
ARM_MASK[:, :3] = True
PRIM = VerifierOutput(
    "primitive", np.full((H, A), 3.0, np.float32), mask=ARM_MASK, choice=0, choice_label="Nudge Left"
)
ABSTAIN = VerifierOutput("primitive", None, parse_status="failed", error="bad JSON")
WEIGHTS = {"pivot": 0.3, "primitive": 0.7}


def test_aggregate_pivot_primitive_0_3_to_0_7() -> None:
    ref, mask = aggregate([PIVOT, PRIM], WEIGHTS)
    expected = np.full((H, A), 1.0)
    expected[:, :3] = 0.3 * 1.0 + 0.7 * 3.0  # both define the arm dims
    np.testing.assert_allclose(ref, expected, rtol=1e-6)  # only Pivot defines the gripper
    assert mask.all() and ref.dtype == np.float32 and mask.dtype == bool


def test_aggregate_renormalises_when_one_abstains() -> None:
    ref, mask = aggregate([PIVOT, ABSTAIN], WEIGHTS)
    np.testing.assert_array_equal(ref, PIVOT.trajectory)
    assert mask.all()


def test_aggregate_masks_out_undefined_entries_without_nominal() -> None:
    ref, mask = aggregate([PRIM], WEIGHTS)
    np.testing.assert_array_equal(mask, ARM_MASK)
    np.testing.assert_allclose(ref[:, :3], 3.0)
    assert (ref[:, 3] == 0).all()


def test_aggregate_fills_undefined_entries_from_nominal() -> None:
    nominal = np.arange(H * A, dtype=np.float32).reshape(H, A)
    ref, mask = aggregate([PRIM], WEIGHTS, nominal=nominal)
    np.testing.assert_allclose(ref[:, :3], 3.0)
    np.testing.assert_array_equal(ref[:, 3], nominal[:, 3])
    assert mask.all()


@pytest.mark.parametrize("outputs", [[], [ABSTAIN], [VerifierOutput("pivot", None), ABSTAIN]])
def test_aggregate_all_abstain_gives_none(outputs) -> None:
    assert aggregate(outputs, WEIGHTS, nominal=np.zeros((H, A))) == (None, None)


def test_aggregate_zero_weight_drops_out() -> None:
    ref, _ = aggregate([PIVOT, PRIM], {"pivot": 0.0, "primitive": 1.0})
    np.testing.assert_allclose(ref[:, :3], 3.0)
    assert aggregate([PIVOT], {"pivot": 0.0}) == (None, None)


def test_aggregate_weights_need_not_sum_to_one() -> None:
    a, _ = aggregate([PIVOT, PRIM], {"pivot": 3.0, "primitive": 7.0})
    b, _ = aggregate([PIVOT, PRIM], WEIGHTS)
    np.testing.assert_allclose(a, b, rtol=1e-6)


def test_aggregate_per_entry_masks_mix() -> None:
    first_half = np.zeros((H, A), bool)
    first_half[:1] = True
    early = VerifierOutput("primitive", np.full((H, A), 5.0, np.float32), mask=first_half, choice=1)
    ref, mask = aggregate([PIVOT, early], {"pivot": 1.0, "primitive": 1.0})
    np.testing.assert_allclose(ref[0], 3.0)
    np.testing.assert_allclose(ref[1:], 1.0)
    assert mask.all()


@pytest.mark.parametrize(
    ("outputs", "weights", "kwargs", "match"),
    [
        ([PIVOT], {"primitive": 1.0}, {}, "no entry for verifier 'pivot'"),
        ([PIVOT], {"pivot": -1.0}, {}, "finite and >= 0"),
        (
            [PIVOT, VerifierOutput("primitive", np.zeros((2, A), np.float32), choice=0)],
            WEIGHTS,
            {},
            "share one",
        ),
        ([PIVOT], {"pivot": 1.0}, {"nominal": np.zeros((H, A + 1))}, "`nominal`"),
        (
            [VerifierOutput("pivot", np.zeros((H, A), np.float32), mask=np.ones((H, 1), bool), choice=0)],
            {"pivot": 1.0},
            {},
            "mask shape",
        ),
    ],
)
def test_aggregate_rejects_bad_inputs(outputs, weights, kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        aggregate(outputs, weights, **kwargs)
