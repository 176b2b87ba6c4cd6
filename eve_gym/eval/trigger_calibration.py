"""Calibration and scoring of a replan trigger: thresholds from calibration rollouts, detection metrics.

Run at the eval boundary on numpy (``eve-calibrate``, :mod:`eve_gym.eval.calibrate`): STAC's threshold
is the 0.95 empirical quantile of the final cumulative scores of successful calibration episodes
(:func:`calibrate_threshold`); :func:`conformal_threshold` is its split-conformal variant and
:func:`alarm_rate_threshold` the threshold that alarms at a target rate. :func:`detection_metrics`
and :func:`detection_time` score a detector against episode outcomes, failure as the positive class.
The trigger rules themselves, called at every replan, are in :mod:`eve_gym.ops.triggers`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from eve_gym.ops.fiper import windowed_mean

__all__ = [
    "alarm_rate_threshold",
    "calibrate_threshold",
    "conformal_threshold",
    "detection_metrics",
    "detection_time",
    "fiper_thresholds",
]


def calibrate_threshold(
    calibration_scores: Sequence[float] | np.ndarray | torch.Tensor, quantile: float = 0.95
) -> float:
    """STAC's threshold: the plain empirical quantile of the calibration statistics.

    Pass one value per *successful* in-distribution calibration episode: its final cumulative
    score (equal to its maximum, since scores are >= 0). This is ``np.quantile`` with numpy's
    default linear interpolation; there is no conformal ``(n + 1)`` correction, as in the reference.

    Args:
        calibration_scores: (E,) float, E >= 1 finite values.
        quantile: in [0, 1]; 0.95 in every official STAC run.

    Returns:
        The threshold, a python float.

    Raises:
        ValueError: on an empty or non-finite input or a quantile outside [0, 1].

    Example:
        >>> round(calibrate_threshold([0.1, 0.2, 0.3, 0.4, 1.0]), 6)  # 0.4 + 0.8 * (1.0 - 0.4)
        0.88
    """
    if isinstance(calibration_scores, torch.Tensor):
        calibration_scores = calibration_scores.detach().cpu().numpy()
    scores = np.asarray(calibration_scores, dtype=np.float64).reshape(-1)
    if scores.size == 0:
        raise ValueError("`calibration_scores` must hold at least one episode, got none")
    if not np.all(np.isfinite(scores)):
        raise ValueError("`calibration_scores` must be finite, got NaN or inf")
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"`quantile` must be in [0, 1], got {quantile}")
    return float(np.quantile(scores, quantile))


def conformal_threshold(
    calibration_scores: Sequence[float] | np.ndarray | torch.Tensor, alpha: float = 0.05
) -> float:
    """Split-conformal threshold: the ``ceil((n + 1)(1 - alpha))``-th smallest of n scores.

    With n exchangeable scores of successful nominal episodes, a new successful episode's score
    exceeds this threshold with probability at most ``alpha`` (FIPER's calibration). Where
    ``ceil((n + 1)(1 - alpha)) > n`` there are too few episodes for that guarantee and the
    threshold is ``inf`` (never alarms): a visible "not enough data", not a made-up number.

    Args:
        calibration_scores: (n,) float, n >= 1 finite values (one per successful episode).
        alpha: the allowed false-alarm rate on successes, in (0, 1).

    Returns:
        The threshold, a python float (``inf`` when n is too small for ``alpha``).

    Raises:
        ValueError: on an empty or non-finite input or ``alpha`` outside (0, 1).

    Example:
        >>> conformal_threshold([0.5, 0.1, 0.4, 0.2, 0.3], alpha=0.2)  # ceil(6 * 0.8) = 5th smallest
        0.5
        >>> conformal_threshold([0.5, 0.1, 0.4, 0.2, 0.3], alpha=0.1)  # ceil(6 * 0.9) = 6 > 5
        inf
    """
    scores = _finite_1d(calibration_scores, "calibration_scores")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"`alpha` must be in (0, 1), got {alpha}")
    n = scores.size
    k = int(np.ceil((n + 1) * (1.0 - alpha) - 1e-9))
    return float("inf") if k > n else float(np.sort(scores)[k - 1])


def fiper_thresholds(
    ace_episodes: Sequence[Sequence[float]],
    rnd_episodes: Sequence[Sequence[float]],
    *,
    window: int,
    alpha: float = 0.05,
) -> dict[str, float]:
    """FIPER's two thresholds from successful nominal calibration episodes (Römer et al. 2025, from the paper).

    Each episode's per-replan scores (action-chunk entropy, RND novelty: :mod:`eve_gym.ops.fiper`) are averaged
    over the same sliding window the alarm uses (:func:`eve_gym.ops.fiper.windowed_mean`); an episode's statistic
    is the largest windowed score it reaches, and each threshold is the split-conformal one over those
    statistics (:func:`conformal_threshold`), so that a new successful episode crosses it with probability at most
    ``alpha`` for each score (the alarm needs both).

    Args:
        ace_episodes, rnd_episodes: one sequence of per-replan scores per successful episode, in the same order.
        window: replans per window (the alarm's).
        alpha: allowed false-alarm rate on successes, per score.

    Returns:
        ``{"ace": threshold, "rnd": threshold, "window": window, "alpha": alpha, "episodes": n}``.

    Example:
        >>> ace = [[1.0, 2.0, 3.0], [0.5, 0.5], [2.0, 2.0, 1.0], [1.0], [4.0, 0.0]]
        >>> # windowed maxima 2.5, 0.5, 2.0, 1.0, 4.0 (a window not yet full averages what it has, as the alarm
        >>> # does); ceil(6 * 0.6) = the 4th smallest
        >>> fiper_thresholds(ace, ace, window=2, alpha=0.4)["ace"]
        2.5
    """

    if len(ace_episodes) != len(rnd_episodes) or not ace_episodes:
        raise ValueError(f"`ace_episodes` and `rnd_episodes` must be one non-empty list per episode, got "
                         f"{len(ace_episodes)} and {len(rnd_episodes)}")

    def episode_max(scores: Sequence[float]) -> float:
        h = torch.as_tensor([float(v) for v in scores], dtype=torch.float32)
        if h.numel() == 0:
            raise ValueError("every calibration episode needs at least one scored replan")
        # the windowed mean at every replan t: over scores [max(0, t - window + 1), t]
        means = [windowed_mean(h[None, : t + 1], window)[0] for t in range(h.numel())]
        return float(torch.stack(means).nan_to_num(float("-inf")).max())

    out = {name: conformal_threshold([episode_max(e) for e in eps], alpha)
           for name, eps in (("ace", ace_episodes), ("rnd", rnd_episodes))}
    return {**out, "window": int(window), "alpha": float(alpha), "episodes": len(ace_episodes)}


def alarm_rate_threshold(
    replan_scores: Sequence[float] | np.ndarray | torch.Tensor, rate: float
) -> float:
    """The threshold at which a fraction ``rate`` of the given per-replan scores alarm (``>=``).

    Pass every replan's score (or cumulative score) of the successful nominal rollouts: a per-step
    rule with this threshold then asks the verifiers at about ``rate`` of the replans of a nominal
    episode, a budget set in calls rather than in a quantile of episode maxima. This is the
    ``1 - rate`` empirical quantile (numpy's linear interpolation); NaN entries are dropped.

    Args:
        replan_scores: (N,) float, N >= 1 finite values after dropping NaN.
        rate: the target fraction of alarming replans, in [0, 1].

    Returns:
        The threshold, a python float.

    Raises:
        ValueError: if nothing finite remains or ``rate`` is outside [0, 1].

    Example:
        >>> alarm_rate_threshold([0.0, 0.1, 0.2, 0.3, 0.4], rate=0.25)
        0.3
    """
    if isinstance(replan_scores, torch.Tensor):
        replan_scores = replan_scores.detach().cpu().numpy()
    values = np.asarray(replan_scores, dtype=np.float64).reshape(-1)
    values = values[~np.isnan(values)]
    values = _finite_1d(values, "replan_scores")
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"`rate` must be in [0, 1], got {rate}")
    return float(np.quantile(values, 1.0 - rate))


def _finite_1d(values, name: str) -> np.ndarray:
    """A flat float64 array of ``values``; raises on an empty or non-finite input."""
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.size == 0:
        raise ValueError(f"`{name}` must hold at least one value, got none")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"`{name}` must be finite, got NaN or inf")
    return array


def _as_bool_1d(values: Sequence[bool] | np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    """A flat numpy bool array of ``values`` (tensors are moved to the CPU)."""
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    array = np.asarray(values)
    if array.ndim != 1:
        raise ValueError(f"`{name}` must be 1-D, got shape {array.shape}")
    return array.astype(bool)


def _ratio(num: int, den: int) -> float:
    """``num / den``, NaN when ``den`` is 0."""
    return num / den if den > 0 else float("nan")


def detection_metrics(
    flagged: Sequence[bool] | np.ndarray | torch.Tensor,
    failed: Sequence[bool] | np.ndarray | torch.Tensor,
) -> dict[str, float | int]:
    """Confusion counts and rates of a failure detector, with failure as the positive class.

    Args:
        flagged: (E,) bool, whether the detector alarmed (episode- or timestep-level).
        failed: (E,) bool, whether the episode failed (the ground-truth positive).

    Returns:
        ``tp``, ``fp``, ``tn``, ``fn``, ``n`` (ints) and ``tpr``, ``tnr``, ``fpr``, ``fnr``,
        ``accuracy``, ``balanced_accuracy`` (floats). A rate whose denominator is 0 is NaN (the
        reference reports 0 there), so "no failures seen" is not read as "missed every failure".

    Raises:
        ValueError: if the inputs are not 1-D or differ in length.

    Example:
        >>> m = detection_metrics([True, True, False, False], [True, False, True, False])
        >>> m["tp"], m["fp"], m["tn"], m["fn"], m["tpr"], m["accuracy"]
        (1, 1, 1, 1, 0.5, 0.5)
    """
    pred = _as_bool_1d(flagged, "flagged")
    label = _as_bool_1d(failed, "failed")
    if pred.shape != label.shape:
        raise ValueError(f"`flagged` and `failed` must match, got {pred.shape} and {label.shape}")
    tp, fp = int(np.sum(pred & label)), int(np.sum(pred & ~label))
    tn, fn = int(np.sum(~pred & ~label)), int(np.sum(~pred & label))
    tpr, tnr = _ratio(tp, tp + fn), _ratio(tn, tn + fp)
    return {
        "tp": tp,
        "fp": fp,
        "tn": tn,
        "fn": fn,
        "n": tp + fp + tn + fn,
        "tpr": tpr,
        "tnr": tnr,
        "fpr": _ratio(fp, fp + tn),
        "fnr": _ratio(fn, fn + tp),
        "accuracy": _ratio(tp + tn, tp + fp + tn + fn),
        "balanced_accuracy": (tpr + tnr) / 2,
    }


def detection_time(triggered: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Index of the first alarm along the last axis, -1 where there is none.

    Multiply by ``n_action_steps`` to turn a replan index into an env step.

    Args:
        triggered: (..., T) bool, alarms per replan; tensor or numpy array.

    Returns:
        (...,) long tensor for tensor input, int64 array for numpy input.

    Example:
        >>> import torch
        >>> detection_time(torch.tensor([[False, True, True], [False, False, False]]))
        tensor([ 1, -1])
    """
    if isinstance(triggered, torch.Tensor):
        hit = triggered.bool()
        first = hit.long().argmax(dim=-1)  # argmax returns the first maximal index
        return torch.where(hit.any(dim=-1), first, torch.full_like(first, -1))
    hit_np = np.asarray(triggered, dtype=bool)
    return np.where(hit_np.any(axis=-1), hit_np.argmax(axis=-1), -1).astype(np.int64)
