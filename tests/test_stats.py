"""Tests for eve_gym.stats.wilson_interval against hand-computed values and scipy."""

from __future__ import annotations

import pytest
from scipy import stats

from eve_gym.stats import wilson_interval


def test_wilson_interval_hand_value_k7_n50():
    # z = 1.959964, z^2 = 3.841459: center = (7 + z^2/2) / (50 + z^2) = 0.165685,
    # half = z / (50 + z^2) * sqrt(50 * 0.14 * 0.86 + z^2 / 4) = 0.096176.
    low, high = wilson_interval(7, 50)
    assert low == pytest.approx(0.0695083, abs=1e-6)
    assert high == pytest.approx(0.2618619, abs=1e-6)


@pytest.mark.parametrize(("k", "n"), [(0, 1), (1, 1), (0, 50), (7, 50), (25, 50), (50, 50), (3, 200)])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_wilson_interval_matches_scipy(k, n, confidence):
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    low, high = wilson_interval(k, n, confidence)
    assert low == pytest.approx(ci.low, abs=1e-12)
    assert high == pytest.approx(ci.high, abs=1e-12)


def test_wilson_interval_edges():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert wilson_interval(0, 10)[0] == 0.0
    assert wilson_interval(10, 10)[1] == 1.0


@pytest.mark.parametrize(
    ("k", "n", "confidence"), [(-1, 5, 0.95), (6, 5, 0.95), (1, -1, 0.95), (1, 5, 1.0), (1, 5, 0.0)]
)
def test_wilson_interval_bad_inputs_raise(k, n, confidence):
    with pytest.raises(ValueError, match="k <= n|confidence"):
        wilson_interval(k, n, confidence)
