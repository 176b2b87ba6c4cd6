"""Tests for eve_gym.metrics against hand-computed values and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eve_gym.metrics import auroc, mcnemar_exact, percentiles, summarize_arm
from eve_gym.stats import wilson_interval


def test_mcnemar_exact_all_rescued():
    base = np.array([False] * 9 + [True] * 5 + [False] * 6)
    steered = np.array([True] * 9 + [True] * 5 + [False] * 6)
    r = mcnemar_exact(base, steered)
    assert (r["rescued"], r["lost"], r["n_pairs"]) == (9, 0, 20)
    assert r["p_value"] == pytest.approx(2 * 0.5**9, rel=1e-12)


def test_mcnemar_exact_hand_values():
    # b=3, c=1: P(X <= 1) + P(X >= 3) for Binomial(4, 1/2) = (1 + 4 + 4 + 1) / 16.
    base = [False, False, False, True]
    steered = [True, True, True, False]
    assert mcnemar_exact(base, steered)["p_value"] == pytest.approx(10 / 16)
    # b = c is no evidence either way.
    assert mcnemar_exact([False, True], [True, False])["p_value"] == pytest.approx(1.0)
    # No discordant pairs at all.
    r = mcnemar_exact([True, False], [True, False])
    assert (r["rescued"], r["lost"], r["p_value"]) == (0, 0, 1.0)


def test_mcnemar_exact_is_symmetric_in_the_arms():
    rng = np.random.default_rng(0)
    base, steered = rng.random(60) < 0.4, rng.random(60) < 0.6
    a, b = mcnemar_exact(base, steered), mcnemar_exact(steered, base)
    assert (a["rescued"], a["lost"]) == (b["lost"], b["rescued"])
    assert a["p_value"] == pytest.approx(b["p_value"])


def test_mcnemar_exact_unpaired_raises():
    with pytest.raises(ValueError, match="paired"):
        mcnemar_exact([True, False], [True])


def _auroc_pairs(scores: np.ndarray, labels: np.ndarray) -> float:
    """P(score_pos > score_neg) + 1/2 P(equal), over every positive-negative pair."""
    pos, neg = scores[labels == 1], scores[labels == 0]
    wins = sum(float(p > n) + 0.5 * float(p == n) for p in pos for n in neg)
    return wins / (len(pos) * len(neg))


def test_auroc_hand_values():
    assert auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert auroc([0.9, 0.8, 0.2, 0.1], [0, 0, 1, 1]) == 0.0
    assert auroc([0.3, 0.3, 0.3, 0.3], [0, 1, 0, 1]) == 0.5
    assert auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    # One tie across classes: pairs (1 vs 1) = 1/2, (2 vs 1) = 1 -> 3/4.
    assert auroc([1.0, 1.0, 2.0], [False, True, True]) == pytest.approx(0.75)


def test_auroc_matches_pairwise_definition_with_ties():
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 5, size=40).astype(float)  # many ties
    labels = (rng.random(40) < 0.3).astype(int)
    assert auroc(scores, labels) == pytest.approx(_auroc_pairs(scores, labels), abs=1e-12)


def test_auroc_one_class_is_nan():
    assert math.isnan(auroc([0.1, 0.2], [1, 1]))
    assert math.isnan(auroc([], []))


@pytest.mark.parametrize(
    ("scores", "labels", "match"),
    [
        ([0.1, 0.2], [0, 2], "0/1"),
        ([0.1, float("nan")], [0, 1], "finite"),
        ([0.1], [0, 1], "must match"),
    ],
)
def test_auroc_bad_inputs_raise(scores, labels, match):
    with pytest.raises(ValueError, match=match):
        auroc(scores, labels)


def test_summarize_arm():
    s = summarize_arm([True] * 7 + [False] * 43)
    assert (s["k"], s["n"], s["rate"]) == (7, 50, 0.14)
    assert (s["ci_low"], s["ci_high"]) == wilson_interval(7, 50)
    empty = summarize_arm([])
    assert (empty["k"], empty["n"], empty["ci_low"], empty["ci_high"]) == (0, 0, 0.0, 1.0)
    assert math.isnan(empty["rate"])


def test_percentiles():
    values = np.arange(1.0, 101.0)
    assert percentiles(values) == {
        "p50": 50.5,
        "p90": pytest.approx(90.1),
        "p99": pytest.approx(99.01),
    }
    assert percentiles([2.0], qs=(0, 100, 99.9)) == {"p0": 2.0, "p100": 2.0, "p99.9": 2.0}
    assert all(math.isnan(v) for v in percentiles([]).values())
    with pytest.raises(ValueError, match="qs"):
        percentiles([1.0], qs=(101,))
