"""Tests for eve_gym.ops.triggers: trigger rules, calibration and detection metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eve_gym.ops.triggers import (
    any_of,
    calibrate_threshold,
    cumulative_trigger,
    detection_metrics,
    detection_time,
    fixed_rate_trigger,
    per_step_trigger,
    progress_stalled,
)

NAN = float("nan")


def test_cumulative_trigger_uses_greater_or_equal():
    cum = torch.tensor([0.49, 0.5, 0.51, NAN])
    assert cumulative_trigger(cum, 0.5).tolist() == [False, True, True, False]


def test_cumulative_trigger_per_env_threshold():
    cum = torch.tensor([0.3, 0.3])
    assert cumulative_trigger(cum, torch.tensor([0.2, 0.4])).tolist() == [True, False]


def test_cumulative_trigger_over_a_cumsum_stays_on():
    scores = torch.tensor([[0.1, 0.2, 0.0, 0.3], [0.0, 0.0, 0.1, 0.0]])
    fired = cumulative_trigger(scores.cumsum(dim=1), 0.3)
    assert fired.tolist() == [[False, True, True, True], [False, False, False, False]]


def test_per_step_trigger_and_nan():
    score = torch.tensor([0.2, 0.5, NAN, 0.9])
    assert per_step_trigger(score, 0.5).tolist() == [False, True, False, True]
    assert per_step_trigger(score, 0.5).dtype == torch.bool


def test_progress_stalled_endpoint_difference():
    history = torch.tensor(
        [
            [-1.0, -0.8, -0.6, -0.4],  # +0.4 over 2 replans
            [-1.0, -0.9, -0.9, -0.88],  # +0.02 over 2 replans
            [-1.0, -0.5, -0.6, -0.7],  # went backwards
            [NAN, NAN, -0.5, -0.5],  # too short a history for window 2
        ]
    )
    assert progress_stalled(history, window=2, min_delta=0.05).tolist() == [
        False,
        True,
        True,
        False,
    ]
    assert progress_stalled(history, window=1, min_delta=0.05).tolist() == [False, True, True, True]


def test_progress_stalled_short_history_never_fires():
    history = torch.zeros(3, 2)
    assert progress_stalled(history, window=2, min_delta=1.0).tolist() == [False] * 3


@pytest.mark.parametrize(("window", "shape"), [(0, (2, 4)), (-1, (2, 4)), (2, (4,))])
def test_progress_stalled_bad_inputs_raise(window, shape):
    with pytest.raises(ValueError, match="window|progress_history"):
        progress_stalled(torch.zeros(shape), window=window, min_delta=0.1)


def test_fixed_rate_trigger_period_and_offset():
    idx = torch.arange(9)
    assert torch.nonzero(fixed_rate_trigger(idx, 4)).flatten().tolist() == [0, 4, 8]
    assert torch.nonzero(fixed_rate_trigger(idx, 4, offset=2)).flatten().tolist() == [2, 6]
    assert fixed_rate_trigger(idx, 1).all()


@pytest.mark.parametrize(("every", "offset"), [(0, 0), (-2, 0), (2, -1), (1.5, 0)])
def test_fixed_rate_trigger_bad_inputs_raise(every, offset):
    with pytest.raises(ValueError, match="every|offset"):
        fixed_rate_trigger(torch.arange(3), every, offset=offset)


def test_any_of_combines_masks():
    a = torch.tensor([True, False, False, False])
    b = torch.tensor([False, False, True, False])
    c = torch.tensor([False, True, False, False])
    assert any_of(a).tolist() == a.tolist()
    assert any_of(a, b, c).tolist() == [True, True, True, False]
    with pytest.raises(ValueError, match="at least one"):
        any_of()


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
