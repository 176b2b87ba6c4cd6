"""Which candidate chunks a verifier shows: cosine farthest-point diversity, and its legible variant (pure maths).

The EVE paper's Pivot verifier draws ``num_paths`` maximally diverse candidates (:func:`select_diverse`);
:func:`select_legible` keeps their drawn end markers apart. The verifier input (``eve_gym.verifiers.inputs``,
the view's framing), Pivot, the oracle and the rollout verifier all choose through here, so none imports
another verifier.

Example:
    >>> import numpy as np
    >>> chunks = np.array([[[1.0, 0.0]], [[0.9, 0.1]], [[0.0, 1.0]], [[-1.0, 0.0]]], np.float32)
    >>> select_diverse(chunks, 3).tolist()  # seed: farthest from the mean; then farthest point
    [3, 0, 2]
"""

from __future__ import annotations

from typing import Literal

import numpy as np

__all__ = ["select_diverse", "select_legible"]


def select_diverse(
    candidates: np.ndarray,
    n: int,
    *,
    seed_index: int | Literal["farthest_from_mean", "first"] = "farthest_from_mean",
) -> np.ndarray:
    """Greedy farthest-point selection of `n` chunks under cosine distance.

    1. Flatten each chunk to a vector x_k of length H*A; d(a, b) = 1 - cos(x_a, x_b)
       (a zero vector has cosine 0 with everything, so distance 1).
    2. Seed: "farthest_from_mean" (default) takes the candidate with the largest cosine distance
       to the mean chunk, an outlier that a mean-seeking policy would not show by itself; "first"
       takes index 0; an int takes that index. The paper does not give its seed rule.
    3. Repeat: add the candidate whose distance to its nearest selected one is largest.
    Every argmax is deterministic with ties to the lowest index (distances rounded to 1e-9).

    Args:
        candidates: (K, H, A) float chunks (any trailing shape; it is flattened).
        n: how many to select, 1 <= n <= K.
        seed_index: the seed rule, see step 2.

    Returns:
        (n,) int64 indices into the K candidates, in selection order.
    """
    x = np.asarray(candidates, dtype=np.float64).reshape(len(candidates), -1)
    k = len(x)
    if not 1 <= n <= k:
        raise ValueError(f"`n` must be in [1, K={k}], got {n}")
    unit = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    dist = np.round(1.0 - unit @ unit.T, 9)
    if seed_index == "farthest_from_mean":
        mean = x.mean(axis=0)
        mean_unit = mean / max(np.linalg.norm(mean), 1e-12)
        seed = int(np.argmax(np.round(1.0 - unit @ mean_unit, 9)))
    elif seed_index == "first":
        seed = 0
    elif isinstance(seed_index, (int, np.integer)) and 0 <= seed_index < k:
        seed = int(seed_index)
    else:
        raise ValueError(f"`seed_index` must be 'farthest_from_mean', 'first' or an index < {k}, got {seed_index!r}")
    chosen = [seed]
    nearest = dist[seed].copy()
    for _ in range(n - 1):
        nearest[chosen] = -np.inf
        nxt = int(np.argmax(nearest))
        chosen.append(nxt)
        nearest = np.minimum(nearest, dist[nxt])
    return np.asarray(chosen, dtype=np.int64)


def select_legible(candidates: np.ndarray, n: int, ends_px: np.ndarray, *, min_separation_px: float) -> np.ndarray:
    """`select_diverse` order, skipping candidates whose drawn end lands too near one already chosen.

    PIVOT's own diversity rule (resample while a new point lies within about two marker radii of
    an accepted one) applied to EVE's cosine farthest-point order: walk `select_diverse(candidates,
    K)` and accept a candidate only if its end pixel is at least `min_separation_px` from every
    accepted end; when fewer than `n` pass, the skipped ones fill up in order. With
    `min_separation_px` = 0 this is `select_diverse(candidates, n)`.

    Args:
        candidates: (K, H, A) chunks.
        n: how many to draw.
        ends_px: (K, 2) end pixel of each candidate's drawn path (NaN: not drawable).
        min_separation_px: the spacing to keep between end markers.

    Example:
        >>> c = np.array([[[1.0, 0.0]], [[0.0, 1.0]], [[-1.0, 0.0]], [[0.0, -1.0]]], np.float32)
        >>> ends = np.array([[0.0, 0.0], [50.0, 0.0], [2.0, 0.0], [0.0, 50.0]])
        >>> select_diverse(c, 3).tolist(), select_legible(c, 3, ends, min_separation_px=20).tolist()
        ([0, 2, 1], [0, 1, 3])
    """
    order = select_diverse(candidates, len(candidates))
    if min_separation_px <= 0:
        return order[:n]
    ends = np.asarray(ends_px, np.float64)
    chosen: list[int] = []
    skipped: list[int] = []
    for i in order:
        if len(chosen) == n:
            break
        e = ends[i]
        far = all(
            not np.isfinite(e).all() or np.linalg.norm(e - ends[j]) >= min_separation_px
            for j in chosen
            if np.isfinite(ends[j]).all()
        )
        (chosen if far else skipped).append(int(i))
    chosen += skipped[: n - len(chosen)]
    return np.asarray(chosen, dtype=np.int64)
