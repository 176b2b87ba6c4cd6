"""Aggregate statistics of run summaries: intervals, paired tests, AUROC, percentiles (a base module:
evaluation and reporting both import it).

Everything here runs at the eval boundary on numpy (tensors are moved to the CPU first) and
returns python scalars, so the results drop straight into ``summary.json``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats

from eve_gym.stats import wilson_interval

__all__ = [
    "auroc",
    "mcnemar_exact",
    "percentiles",
    "summarize_arm",
]

ArrayLike = Sequence[float] | Sequence[bool] | np.ndarray


def _as_1d(values: ArrayLike, name: str, dtype: type | None = None) -> np.ndarray:
    """A flat numpy array of ``values``; torch tensors are detached and moved to the CPU."""
    if hasattr(values, "detach"):
        values = values.detach().cpu().numpy()  # type: ignore[union-attr]
    array = np.asarray(values, dtype=dtype)
    if array.ndim != 1:
        raise ValueError(f"`{name}` must be 1-D, got shape {array.shape}")
    return array


def mcnemar_exact(base_success: ArrayLike, steered_success: ArrayLike) -> dict[str, float | int]:
    """Exact McNemar test of paired outcomes (same seeds, two arms).

    Only discordant pairs carry information: ``rescued`` = b (base failed, steered succeeded),
    ``lost`` = c (base succeeded, steered failed). Under the null b ~ Binomial(b + c, 1/2), and
    the p-value is the exact two-sided binomial test (``scipy.stats.binomtest``), 1.0 when
    ``b + c = 0``.

    Args:
        base_success: (E,) bool, outcome of each seed under the base policy.
        steered_success: (E,) bool, outcome of the same seeds under the steered policy.

    Returns:
        ``rescued``, ``lost``, ``n_pairs`` (ints) and ``p_value`` (float).

    Raises:
        ValueError: if the inputs are not 1-D or differ in length.

    Example:
        >>> r = mcnemar_exact([False] * 9 + [True], [True] * 10)
        >>> r["rescued"], r["lost"], r["p_value"] == 2 * 0.5**9
        (9, 0, True)
    """
    base = _as_1d(base_success, "base_success").astype(bool)
    steered = _as_1d(steered_success, "steered_success").astype(bool)
    if base.shape != steered.shape:
        raise ValueError(
            "`base_success` and `steered_success` must be paired (same length), got "
            f"{base.shape} and {steered.shape}"
        )
    rescued = int(np.sum(~base & steered))
    lost = int(np.sum(base & ~steered))
    discordant = rescued + lost
    p_value = 1.0 if discordant == 0 else float(stats.binomtest(rescued, discordant, 0.5).pvalue)
    return {"rescued": rescued, "lost": lost, "n_pairs": int(base.size), "p_value": p_value}


def auroc(scores: ArrayLike, labels: ArrayLike) -> float:
    """Area under the ROC curve by the Mann–Whitney rank formula, ties counted as 1/2.

    Steps: rank all scores with average ranks for ties (``scipy.stats.rankdata``);
    ``U = sum(ranks of positives) - n_pos (n_pos + 1) / 2``; ``AUROC = U / (n_pos n_neg)``, the
    probability that a random positive scores above a random negative.

    Args:
        scores: (E,) float, higher means "more likely positive"; must be finite.
        labels: (E,) bool or {0, 1}, 1 = positive (failure).

    Returns:
        AUROC in [0, 1], or NaN when either class is empty.

    Raises:
        ValueError: on mismatched lengths, non-finite scores or labels other than 0/1.

    Example:
        >>> auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1])
        1.0
        >>> auroc([0.5, 0.5], [0, 1])
        0.5
    """
    s = _as_1d(scores, "scores", dtype=np.float64)
    raw = _as_1d(labels, "labels")
    if s.shape != raw.shape:
        raise ValueError(f"`scores` and `labels` must match, got {s.shape} and {raw.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("`scores` must be finite, got NaN or inf")
    if not np.all((raw == 0) | (raw == 1)):
        raise ValueError(f"`labels` must be 0/1 or bool, got values {np.unique(raw).tolist()}")
    y = raw.astype(bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = stats.rankdata(s)
    u = float(ranks[y].sum()) - n_pos * (n_pos + 1) / 2
    return u / (n_pos * n_neg)


def summarize_arm(successes: ArrayLike, confidence: float = 0.95) -> dict[str, float | int]:
    """Success count, rate and Wilson interval of one arm.

    Args:
        successes: (E,) bool, one entry per episode.
        confidence: level of the Wilson interval.

    Returns:
        ``k``, ``n`` (ints), ``rate`` (NaN when n = 0), ``ci_low``, ``ci_high`` (floats).

    Example:
        >>> s = summarize_arm([True] * 7 + [False] * 43)
        >>> s["k"], s["n"], s["rate"], round(s["ci_low"], 4)
        (7, 50, 0.14, 0.0695)
    """
    outcome = _as_1d(successes, "successes").astype(bool)
    k, n = int(outcome.sum()), int(outcome.size)
    low, high = wilson_interval(k, n, confidence)
    rate = k / n if n > 0 else float("nan")
    return {"k": k, "n": n, "rate": rate, "ci_low": low, "ci_high": high}


def percentiles(values: ArrayLike, qs: Sequence[float] = (50, 90, 99)) -> dict[str, float]:
    """Percentiles of a sample (e.g. latencies in seconds), numpy's linear interpolation.

    Args:
        values: (E,) float.
        qs: percentiles in [0, 100].

    Returns:
        ``{"p50": ..., "p90": ...}``, keys ``f"p{q:g}"``; NaN values if ``values`` is empty.

    Raises:
        ValueError: if a q lies outside [0, 100].

    Example:
        >>> percentiles([1.0, 2.0, 3.0, 4.0, 5.0], qs=(50, 90))
        {'p50': 3.0, 'p90': 4.6}
    """
    v = _as_1d(values, "values", dtype=np.float64)
    q = [float(x) for x in qs]
    if any(not 0.0 <= x <= 100.0 for x in q):
        raise ValueError(f"`qs` must lie in [0, 100], got {list(qs)}")
    if v.size == 0:
        return {f"p{x:g}": float("nan") for x in q}
    return {f"p{x:g}": float(np.percentile(v, x)) for x in q}
