"""Tests for eve_gym.eval.trigger_calibration: thresholds from calibration scores, detection metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eve_gym.eval.trigger_calibration import (
    alarm_rate_threshold,
    calibrate_threshold,
    conformal_threshold,
    detection_metrics,
    detection_time,
)

NAN = float("nan")


def test_calibrate_threshold_is_numpy_linear_quantile():
    rng = np.random.default_rng(0)
    scores = rng.gamma(2.0, size=37)
    assert calibrate_threshold(scores) == float(np.quantile(scores, 0.95))
    assert calibrate_threshold(torch.from_numpy(scores), 0.5) == float(np.median(scores))
    # Hand value: 20 scores 1..20, position 0.95 * 19 = 18.05 -> 19 + 0.05 * 1.
    assert calibrate_threshold(np.arange(1.0, 21.0)) == pytest.approx(19.05)
    assert calibrate_threshold([3.0]) == 3.0


@pytest.mark.parametrize(
    ("scores", "quantile", "match"),
    [([], 0.95, "at least one"), ([1.0, NAN], 0.95, "finite"), ([1.0], 1.5, "quantile")],
)
def test_calibrate_threshold_bad_inputs_raise(scores, quantile, match):
    with pytest.raises(ValueError, match=match):
        calibrate_threshold(scores, quantile)


def test_detection_metrics_counts_and_rates():
    flagged = [True, True, True, False, False, False, True]
    failed = [True, True, False, True, False, False, False]
    m = detection_metrics(flagged, failed)
    assert (m["tp"], m["fp"], m["tn"], m["fn"], m["n"]) == (2, 2, 2, 1, 7)
    assert m["tpr"] == pytest.approx(2 / 3)
    assert m["tnr"] == pytest.approx(2 / 4)
    assert m["fpr"] == pytest.approx(2 / 4)
    assert m["fnr"] == pytest.approx(1 / 3)
    assert m["accuracy"] == pytest.approx(4 / 7)
    assert m["balanced_accuracy"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    torch_m = detection_metrics(torch.tensor(flagged), torch.tensor(failed))
    assert torch_m == m


def test_detection_metrics_undefined_rates_are_nan():
    m = detection_metrics([True, False], [False, False])
    assert math.isnan(m["tpr"]) and math.isnan(m["fnr"])
    assert m["tnr"] == 0.5 and m["accuracy"] == 0.5


def test_detection_metrics_bad_inputs_raise():
    with pytest.raises(ValueError, match="must match"):
        detection_metrics([True, False], [True])
    with pytest.raises(ValueError, match="1-D"):
        detection_metrics([[True]], [[True]])


def test_detection_time_first_alarm_or_minus_one():
    triggered = [
        [False, False, True, True],
        [False, False, False, False],
        [True, False, True, False],
    ]
    got = detection_time(torch.tensor(triggered))
    assert got.dtype == torch.long and got.tolist() == [2, -1, 0]
    got_np = detection_time(np.array(triggered))
    assert got_np.dtype == np.int64 and got_np.tolist() == [2, -1, 0]


def test_conformal_threshold_is_the_ceil_n_plus_1_rank():
    scores = np.arange(1, 20, dtype=float)[::-1]  # 19 scores 1..19, unsorted
    assert conformal_threshold(scores, 0.1) == 18.0  # ceil(20 * 0.9) = 18th smallest
    assert conformal_threshold(scores, 0.05) == 19.0  # ceil(20 * 0.95) = 19
    assert conformal_threshold(scores, 0.01) == math.inf  # ceil(20 * 0.99) = 20 > 19
    # more conservative than the plain quantile it replaces
    assert conformal_threshold(scores, 0.1) >= calibrate_threshold(scores, 0.9)


def test_conformal_threshold_bounds_the_false_alarm_rate_on_exchangeable_scores():
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(300):
        calib, new = rng.exponential(size=30), rng.exponential(size=200)
        rates.append(np.mean(new > conformal_threshold(calib, 0.2)))
    assert np.mean(rates) <= 0.2  # guaranteed in expectation; about 0.19 here


@pytest.mark.parametrize(("scores", "alpha", "match"), [([], 0.1, "at least one value"),
                                                        ([1.0, NAN], 0.1, "must be finite"),
                                                        ([1.0], 0.0, "`alpha` must be in")])
def test_conformal_threshold_bad_inputs_raise(scores, alpha, match):
    with pytest.raises(ValueError, match=match):
        conformal_threshold(scores, alpha)


def test_alarm_rate_threshold_alarms_at_the_target_rate():
    rng = np.random.default_rng(1)
    scores = rng.normal(size=5000)
    for rate in (0.05, 0.25, 0.5):
        thr = alarm_rate_threshold(np.append(scores, [NAN, NAN]), rate)  # NaN (no score yet) dropped
        assert abs(np.mean(scores >= thr) - rate) < 0.002
    with pytest.raises(ValueError, match="at least one value"):
        alarm_rate_threshold([NAN], 0.1)
    with pytest.raises(ValueError, match="`rate` must be in"):
        alarm_rate_threshold([0.1], 1.5)


def test_fiper_thresholds_bound_the_false_alarm_rate_on_held_out_successes():
    """Per score, the conformal threshold over successful episodes' windowed maxima: on held-out episodes from the
    same distribution each score crosses it at a rate <= alpha (plus sampling error), and the alarm, which needs
    both, no more often."""
    from eve_gym.eval.trigger_calibration import fiper_thresholds
    from eve_gym.ops.fiper import fiper_alarm

    g = np.random.default_rng(0)

    def episodes(n):
        return [list(g.gamma(2.0, 1.0, size=g.integers(5, 20))) for _ in range(n)]

    ace, rnd = episodes(200), episodes(200)
    thr = fiper_thresholds(ace, rnd, window=3, alpha=0.1)
    assert thr["window"] == 3 and thr["alpha"] == 0.1 and thr["episodes"] == 200
    assert 0 < thr["ace"] < math.inf and 0 < thr["rnd"] < math.inf
    held_a, held_r = episodes(1000), episodes(1000)
    alarms = []  # an episode false-alarms if the alarm fires at any of its replans
    for a, r in zip(held_a, held_r):
        n = min(len(a), len(r))
        ever = any(
            bool(fiper_alarm(torch.tensor([a[: t + 1]]), torch.tensor([r[: t + 1]]), thr["ace"], thr["rnd"], 3)[0])
            for t in range(n)
        )
        alarms.append(ever)
    assert np.mean(alarms) <= 0.1 + 0.03
    with pytest.raises(ValueError, match="one non-empty list per episode"):
        fiper_thresholds([[1.0]], [], window=2)
    assert fiper_thresholds([[1.0]] * 3, [[1.0]] * 3, window=2, alpha=0.05)["ace"] == math.inf  # too few episodes
