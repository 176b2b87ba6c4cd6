"""Statistics that more than one package reports: the binomial interval of a success rate.

A base module (numpy/scipy only, no eve_gym import), so the summary statistics (:mod:`eve_gym.metrics`), training's
model cards (:mod:`eve_gym.training.train`) and reporting use one formula.
"""

from __future__ import annotations

import math

from scipy import stats

__all__ = ["wilson_interval"]


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``k / n``.

    Steps (Wilson 1927; the form of Newcombe 1998, eq. 3, as ``scipy.stats.binomtest``):

    1. ``z = Phi^{-1}(1/2 + confidence/2)``, ``p = k / n``.
    2. ``center = (k + z^2/2) / (n + z^2)``,
       ``half = z / (n + z^2) * sqrt(n p (1 - p) + z^2 / 4)``.
    3. ``(center - half, center + half)``, with the low end exactly 0 at ``k = 0`` and the high
       end exactly 1 at ``k = n``.

    Args:
        k: successes, ``0 <= k <= n``.
        n: trials, >= 0; ``n = 0`` gives the uninformative ``(0.0, 1.0)``.
        confidence: two-sided level in (0, 1).

    Returns:
        ``(low, high)`` python floats.

    Raises:
        ValueError: if ``k``, ``n`` or ``confidence`` is out of range.

    Example:
        >>> low, high = wilson_interval(7, 50)
        >>> round(low, 4), round(high, 4)
        (0.0695, 0.2619)
        >>> wilson_interval(0, 0)
        (0.0, 1.0)
    """
    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence}")
    if n == 0:
        return 0.0, 1.0
    z = float(stats.norm.ppf(0.5 + 0.5 * confidence))
    p = k / n
    center = (k + z * z / 2) / (n + z * z)
    half = z / (n + z * z) * math.sqrt(n * p * (1 - p) + z * z / 4)
    low = 0.0 if k == 0 else max(0.0, center - half)
    high = 1.0 if k == n else min(1.0, center + half)
    return low, high
