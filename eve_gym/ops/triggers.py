"""Replan triggers (when to call the verifiers) and the calibration and scoring of a detector.

The trigger rules are pure functions over (B,) or (B, T) tensors, one row per env, which the
STACMonitor wrapper calls at every replan. STAC's headline detector (agiachris/sentinel,
``ep_iid_cum`` in sentinel/bc/ood_detection/metric_utils.py) alarms when the within-episode
cumulative score reaches a threshold set at the 0.95 empirical quantile of the final cumulative
scores of successful calibration episodes; the EVE paper's Algorithm 1 reads as a per-step test.
:func:`calibrate_threshold` and :func:`detection_metrics` run at the eval boundary, on numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

__all__ = [
    "any_of",
    "calibrate_threshold",
    "cumulative_trigger",
    "detection_metrics",
    "detection_time",
    "fixed_rate_trigger",
    "per_step_trigger",
    "progress_stalled",
]


def cumulative_trigger(cum_score: torch.Tensor, threshold: float | torch.Tensor) -> torch.Tensor:
    """STAC's alarm rule: ``cum_score >= threshold`` (note ``>=``).

    ``cum_score`` is the plain within-episode sum of the per-replan scores (no normalisation,
    no decay), so once it fires it keeps firing until the episode resets.

    Args:
        cum_score: (B,) float, cumulative STAC score of each env; NaN never fires.
        threshold: a float, or a (B,) float tensor.

    Returns:
        (B,) bool.

    Example:
        >>> import torch
        >>> cumulative_trigger(torch.tensor([0.1, 0.5, 0.9]), 0.5)
        tensor([False,  True,  True])
    """
    return torch.as_tensor(cum_score) >= threshold


def per_step_trigger(score: torch.Tensor, threshold: float | torch.Tensor) -> torch.Tensor:
    """The per-replan reading of the EVE paper's Algorithm 1: ``score >= threshold``.

    Args:
        score: (B,) float, this replan's STAC score; NaN (no previous replan) never fires.
        threshold: a float, or a (B,) float tensor.

    Returns:
        (B,) bool.

    Example:
        >>> import torch
        >>> per_step_trigger(torch.tensor([0.2, float("nan"), 0.7]), 0.5)
        tensor([False, False,  True])
    """
    return torch.as_tensor(score) >= threshold


def progress_stalled(progress_history: torch.Tensor, window: int, min_delta: float) -> torch.Tensor:
    """Fires where progress improved by less than ``min_delta`` over the last ``window`` replans.

    The improvement is ``progress[:, -1] - progress[:, -1 - window]``, the change between the
    latest replan and the one ``window`` replans earlier. Rows with fewer than ``window + 1``
    entries, or with NaN at either end (NaN left-pads envs with a shorter history), never fire.

    Args:
        progress_history: (B, T) float, per-replan progress, higher is better (e.g. the negative
            distance to the goal), oldest first.
        window: number of replans to look back, >= 1.
        min_delta: the improvement that counts as progress.

    Returns:
        (B,) bool.

    Raises:
        ValueError: if ``progress_history`` is not 2-D or ``window`` < 1.

    Example:
        >>> import torch
        >>> history = torch.tensor([[-0.50, -0.40, -0.30],   # closing in
        ...                         [-0.50, -0.50, -0.49],   # stuck
        ...                         [float("nan"), -0.50, -0.50]])  # too short a history
        >>> progress_stalled(history, window=2, min_delta=0.05)
        tensor([False,  True, False])
    """
    history = torch.as_tensor(progress_history)
    if history.ndim != 2:
        raise ValueError(f"`progress_history` must be (B, T), got {tuple(history.shape)}")
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"`window` must be an int >= 1, got {window!r}")
    if history.shape[1] <= window:
        return torch.zeros(history.shape[0], dtype=torch.bool, device=history.device)
    improvement = history[:, -1] - history[:, -1 - window]
    # NaN compares False, so padded rows never fire.
    return improvement < min_delta


def fixed_rate_trigger(replan_index: torch.Tensor, every: int, *, offset: int = 0) -> torch.Tensor:
    """Fires at replans ``offset, offset + every, offset + 2 * every, ...`` (a fixed-rate baseline).

    Args:
        replan_index: (B,) long, the 0-based index of this replan within each env's episode.
        every: the period in replans, >= 1 (``every=1`` fires at every replan).
        offset: the first replan that fires, >= 0; 0 includes the episode's first replan.

    Returns:
        (B,) bool.

    Raises:
        ValueError: if ``every`` < 1 or ``offset`` < 0.

    Example:
        >>> import torch
        >>> fixed_rate_trigger(torch.arange(7), every=3)
        tensor([ True, False, False,  True, False, False,  True])
        >>> fixed_rate_trigger(torch.arange(7), every=3, offset=1)
        tensor([False,  True, False, False,  True, False, False])
    """
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"`every` must be an int >= 1, got {every!r}")
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
        raise ValueError(f"`offset` must be an int >= 0, got {offset!r}")
    shifted = torch.as_tensor(replan_index) - offset
    return (shifted >= 0) & (shifted % every == 0)


def any_of(*masks: torch.Tensor) -> torch.Tensor:
    """Element-wise OR of one or more trigger masks of broadcastable shapes.

    Args:
        *masks: (B,) bool tensors.

    Returns:
        (B,) bool.

    Raises:
        ValueError: if no mask is given.

    Example:
        >>> import torch
        >>> any_of(torch.tensor([True, False, False]), torch.tensor([False, False, True]))
        tensor([ True, False,  True])
    """
    if not masks:
        raise ValueError("`any_of` needs at least one mask")
    out = torch.as_tensor(masks[0]).bool()
    for mask in masks[1:]:
        out = out | torch.as_tensor(mask).bool()
    return out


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
