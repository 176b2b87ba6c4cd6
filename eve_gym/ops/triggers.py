"""Replan triggers: when to call the verifiers.

The trigger rules are pure functions over (B,) or (B, T) tensors, one row per env, which the
STACMonitor wrapper calls at every replan. STAC's headline detector (agiachris/sentinel,
``ep_iid_cum`` in sentinel/bc/ood_detection/metric_utils.py) alarms when the within-episode
cumulative score reaches a threshold set at the 0.95 empirical quantile of the final cumulative
scores of successful calibration episodes; the EVE paper's Algorithm 1 reads as a per-step test.
Besides STAC: blind schedules (:func:`fixed_rate_trigger`, :func:`first_n_trigger`, and
:func:`random_trigger`, the matched-budget control every informed trigger must beat), a budgeted
rank rule (:func:`budget_trigger`) and FIPER-style within-replan action-chunk dispersion
(:func:`chunk_dispersion`, no wait for the next replan). Thresholds are calibrated and detectors
scored at the eval boundary, in :mod:`eve_gym.eval.trigger_calibration`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "chunk_features",
    "any_of",
    "budget_trigger",
    "chunk_dispersion",
    "cumulative_trigger",
    "first_n_trigger",
    "fixed_rate_trigger",
    "per_step_trigger",
    "progress_stalled",
    "random_trigger",
    "refractory",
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


def first_n_trigger(replan_index: torch.Tensor, n: int) -> torch.Tensor:
    """Front-loading: fires at the first ``n`` replans of an episode (``replan_index < n``).

    Shifted failures are mostly decided early (a missed grasp), so this blind schedule spends its
    calls where they can still change the outcome.

    Args:
        replan_index: (B,) long, the 0-based index of this replan (0 = the reset's chunk).
        n: how many replans fire, >= 0 (0 never fires).

    Returns:
        (B,) bool.

    Raises:
        ValueError: if ``n`` is not an int >= 0.

    Example:
        >>> import torch
        >>> first_n_trigger(torch.arange(5), n=2)
        tensor([ True,  True, False, False, False])
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"`n` must be an int >= 0, got {n!r}")
    return torch.as_tensor(replan_index) < n


def random_trigger(p: float, num_envs: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """The matched-budget control: an independent Bernoulli(``p``) draw per env and replan.

    Draws exactly ``num_envs`` uniforms from ``generator`` and fires where ``u < p``, so two arms
    that share the generator's state fire on nested sets of replans (``p1 < p2`` implies every
    replan that fires at ``p1`` fires at ``p2``): common random numbers across the budget sweep.

    Args:
        p: firing probability per replan, in [0, 1].
        num_envs: B.
        generator: the source of the uniforms (reseed it per episode for a replayable schedule).

    Returns:
        (B,) bool.

    Raises:
        ValueError: if ``p`` is outside [0, 1].

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> random_trigger(0.5, 4, g).tolist()
        [True, False, True, True]
        >>> random_trigger(1.0, 2).tolist(), random_trigger(0.0, 2).tolist()
        ([True, True], [False, False])
    """
    if not 0.0 <= float(p) <= 1.0:
        raise ValueError(f"`p` must be in [0, 1], got {p}")
    return torch.rand(num_envs, generator=generator) < p


def budget_trigger(score: torch.Tensor, history: torch.Tensor, used: torch.Tensor, budget: int,
                   quantile: float = 0.75) -> torch.Tensor:
    """At most ``budget`` calls per episode, spent on the replans whose score ranks highest so far.

    Rule (online, no calibration): fire where budget remains (``used < budget``), this replan's
    score is finite, and it is at least the ``quantile``-quantile (``torch.nanquantile``, linear
    interpolation) of this episode's scores so far, the current one included. ``quantile=1.0``
    fires only on a new running maximum (ties count); lower values fire more readily. The first
    finite score of an episode always fires (it is its own maximum), so some budget goes early.

    Args:
        score: (B,) float, this replan's score; NaN never fires.
        history: (B, T) float, this episode's scores up to and including this replan, oldest
            first; NaN entries (no score yet, or padding) are ignored.
        used: (B,) long, calls this trigger already spent in the episode.
        budget: M, the most calls per episode, >= 0.
        quantile: in [0, 1].

    Returns:
        (B,) bool.

    Raises:
        ValueError: on a ``budget`` < 0, a ``quantile`` outside [0, 1] or a non-2-D ``history``.

    Example:
        >>> import torch
        >>> hist = torch.tensor([[0.1, 0.3, 0.2], [0.1, 0.3, 0.5], [0.1, 0.3, 0.5]])
        >>> budget_trigger(hist[:, -1], hist, torch.tensor([0, 0, 2]), budget=2, quantile=1.0)
        tensor([False,  True, False])
    """
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 0:
        raise ValueError(f"`budget` must be an int >= 0, got {budget!r}")
    if not 0.0 <= float(quantile) <= 1.0:
        raise ValueError(f"`quantile` must be in [0, 1], got {quantile}")
    hist = torch.as_tensor(history, dtype=torch.float32)
    if hist.ndim != 2:
        raise ValueError(f"`history` must be (B, T), got {tuple(hist.shape)}")
    s = torch.as_tensor(score, dtype=torch.float32)
    if hist.shape[1] == 0:
        return torch.zeros(s.shape, dtype=torch.bool)
    # an all-NaN row gives a NaN quantile, and NaN compares False
    q = torch.nanquantile(hist, float(quantile), dim=1)
    return torch.isfinite(s) & (torch.as_tensor(used) < budget) & (s >= q - 1e-12 * q.abs())


def chunk_features(chunks, *, rows=None, action_dims=None) -> torch.Tensor:
    """(B, K, H, A) candidate chunks -> (B, K, F) float64 features: the chosen ``rows`` (H) and ``action_dims``
    (A) of each candidate, flattened (what the dispersion and FIPER's entropy are computed on).

    Raises:
        ValueError: if ``chunks`` is not 4-D.
    """
    x = torch.as_tensor(chunks)
    if x.ndim != 4:
        raise ValueError(f"`chunks` must be (B, K, H, A), got {tuple(x.shape)}")
    if rows is not None:
        x = x[:, :, rows]
    if action_dims is not None:
        x = x[..., list(action_dims)]
    return x.reshape(x.shape[0], x.shape[1], -1).double()


def chunk_dispersion(chunks: torch.Tensor, *, rows: slice | None = None,
                     action_dims: Sequence[int] | None = None) -> torch.Tensor:
    """FIPER-style dispersion of the K candidates of ONE replan: the trace of their covariance.

    Each candidate's rows ``rows`` (the ones about to be executed) and dims ``action_dims`` (all
    but the gripper, as for STAC) are flattened to a vector; the score is the sum over features of
    the unbiased variance across the K candidates, which equals half their mean pairwise squared
    distance. It needs no previous replan, so it can alarm at the reset's chunk. It is a plain
    second moment, not FIPER's multi-modality-aware entropy: two tight modes far apart score high.

    Args:
        chunks: (B, K, H, A) float candidates.
        rows: which chunk rows to compare, e.g. ``slice(offset, offset + n_action_steps)``;
            None = all H rows.
        action_dims: which action dims to keep; None = all.

    Returns:
        (B,) float, >= 0; NaN where K < 2 (no spread is measurable from one sample).

    Raises:
        ValueError: if ``chunks`` is not 4-D.

    Example:
        >>> import torch
        >>> c = torch.zeros(1, 2, 3, 2)
        >>> c[0, 1] = 1.0  # two candidates 1 apart in every entry: 6 features of variance 0.5
        >>> chunk_dispersion(c), chunk_dispersion(c, rows=slice(0, 1), action_dims=[0])
        (tensor([3.]), tensor([0.5000]))
    """
    x = chunk_features(chunks, rows=rows, action_dims=action_dims)
    if x.shape[1] < 2:
        return torch.full((x.shape[0],), float("nan"))
    return x.var(dim=1, unbiased=True).sum(dim=-1).float()


def refractory(triggered: torch.Tensor, replan_index: torch.Tensor, last_fired: torch.Tensor,
               min_gap: int) -> torch.Tensor:
    """Drops alarms within ``min_gap`` replans of the last one (a detector's refractory period).

    With a held reference (``GuidedIncorporation(hold=1)``) a gap of 1 asks at most every other
    replan and lets the unexpired half of the last answer guide the replan in between.

    Args:
        triggered: (B,) bool, the detectors' alarms at this replan.
        replan_index: (B,) long, this replan's index in each env's episode.
        last_fired: (B,) long, the replan of each env's last kept alarm (a large negative number if none).
        min_gap: replans to stay silent after a kept alarm, >= 0 (0 keeps every alarm).

    Example:
        >>> import torch
        >>> refractory(torch.tensor([True, True]), torch.tensor([3, 3]), torch.tensor([2, 1]), 1).tolist()
        [False, True]
    """
    if min_gap < 0:
        raise ValueError(f"`min_gap` must be >= 0, got {min_gap}")
    return triggered & ((replan_index - last_fired) > min_gap)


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

