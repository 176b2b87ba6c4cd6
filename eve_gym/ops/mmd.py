"""Biased RBF-kernel MMD and the STAC temporal-consistency score, batched over envs.

STAC (Agia et al., "Unpacking Failure Modes of Generative Policies") scores a replan by how much
the candidate chunks sampled now disagree with the ones sampled at the previous replan on the
steps the two calls share. The reference is ``compute_mmd_rbf`` and ``compute_temporal_error`` in
agiachris/sentinel:sentinel/bc/ood_detection/error_utils.py; this module reproduces their numerics:

1. Overlap: previous chunks keep steps ``[k, H)``, current chunks keep steps ``[0, H - k)``, where
   ``k = n_action_steps`` (the steps executed between the two calls). Each segment is flattened
   row-major to a ``((H - k) * A',)`` vector; there is no per-dimension normalisation.
2. Kernel: ``k(a, b) = exp(-gamma * ||a - b||^2)``, scikit-learn's ``rbf_kernel``. The reference
   docstring writes ``/ 2`` in the exponent but the code has none, and neither has this module.
3. Estimator: the biased V-statistic ``mean(Kxx) + mean(Kyy) - 2 mean(Kxy)`` with diagonals
   included. It is >= 0, so a cumulative sum of scores never decreases.

NOTE: the biased estimator has a floor. If both sets are drawn from one distribution its
expectation is ``(1/N + 1/M) * (1 - kappa)``, where ``kappa = E k(a, a')`` over independent
pairs (see :func:`mmd_floor`). With ``N = M = K`` candidates that is ``(2/K) (1 - kappa)``: it
tends to ``2/K`` when the bandwidth is small against the spread of the candidates, and is about
``(2/K) (1 - e^{-1/2})`` with the median heuristic in high dimension. A threshold calibrated with
one K does not transfer to another K.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

__all__ = [
    "GammaSpec",
    "median_heuristic_gamma",
    "mmd_floor",
    "mmd_rbf",
    "mmd_rbf_batched",
    "overlap_segments",
    "stac_score",
]

GammaSpec = float | Literal["median"] | None
"""Bandwidth choice: None for ``1 / D``, ``"median"`` for the median heuristic, or a float > 0."""


def _pooled_sq_dists(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances within the pooled set ``[x; y]``.

    Args:
        x: (B, N, D) float.
        y: (B, M, D) float.

    Returns:
        (B, N + M, N + M) float, with exact zeros on the diagonal and between duplicate rows.
    """
    z = torch.cat([x, y], dim=-2)
    # NOTE: the matmul form of cdist loses exact zeros for duplicate rows, which the median
    # heuristic must drop; the difference form keeps them and never builds a (B, P, P, D) tensor.
    return torch.cdist(z, z, compute_mode="donot_use_mm_for_euclid_dist").square()


def _median_from_sq_dists(d2: torch.Tensor) -> torch.Tensor:
    """``1 / (2 * median(d2[d2 > 0]))`` per batch row, as numpy's median (mean of the middle two).

    Rows whose entries are all zero (every pooled point coincides) get gamma 1: any bandwidth
    gives an MMD of exactly 0 there, where the reference would return NaN.
    """
    flat = d2.flatten(start_dim=1)
    positive = flat > 0
    count = positive.sum(dim=-1, keepdim=True)
    ordered = torch.where(positive, flat, torch.full_like(flat, float("inf"))).sort(dim=-1).values
    lo = ordered.gather(-1, ((count - 1) // 2).clamp_min(0))
    hi = ordered.gather(-1, (count // 2).clamp_max(flat.shape[-1] - 1))
    median = 0.5 * (lo + hi)
    gamma = 1.0 / (2.0 * median)
    return torch.where(count > 0, gamma, torch.ones_like(gamma)).squeeze(-1)


def median_heuristic_gamma(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Median-heuristic bandwidth of STAC's ``gamma="median"`` variant.

    ``gamma = 1 / (2 * median(d2))``, with ``d2`` every pairwise squared distance of the pooled set
    ``[x; y]`` over the full matrix (both triangles), entries equal to 0 removed (the diagonal and
    exact duplicates). The median averages the two middle values, as ``np.median`` does.

    Args:
        x: (B, N, D) float.
        y: (B, M, D) float.

    Returns:
        (B,) float, one gamma per batch row; 1.0 for a row whose pooled points all coincide.

    Example:
        >>> import torch
        >>> x = torch.tensor([[[0.0], [1.0]]])
        >>> y = torch.tensor([[[3.0]]])
        >>> median_heuristic_gamma(x, y)  # d2 > 0: 1, 1, 4, 4, 9, 9; median 4
        tensor([0.1250])
    """
    _check_sets(x, y, batched=True)
    return _median_from_sq_dists(_pooled_sq_dists(*_promote(x, y)))


def _resolve_gamma(
    gamma: GammaSpec | torch.Tensor, d2: torch.Tensor, num_features: int
) -> torch.Tensor:
    """Turn a bandwidth choice into a (B,) tensor matching ``d2``'s dtype and device."""
    batch = d2.shape[0]
    if gamma is None:
        return d2.new_full((batch,), 1.0 / num_features)
    if isinstance(gamma, str):
        if gamma != "median":
            raise ValueError(f'`gamma` must be None, "median" or a float > 0, got {gamma!r}')
        return _median_from_sq_dists(d2)
    if isinstance(gamma, torch.Tensor):
        g = gamma.to(dtype=d2.dtype, device=d2.device)
        if g.ndim > 1 or (g.ndim == 1 and g.shape[0] != batch):
            raise ValueError(
                f"tensor `gamma` must have shape () or ({batch},), got {tuple(g.shape)}"
            )
        if not bool(torch.all(torch.isfinite(g) & (g > 0))):
            raise ValueError(f"`gamma` must be finite and > 0, got {g}")
        return g.expand(batch)
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)):
        raise TypeError(f'`gamma` must be None, "median" or a float, got {type(gamma).__name__}')
    if not (np.isfinite(gamma) and gamma > 0):
        raise ValueError(f"`gamma` must be finite and > 0, got {gamma}")
    return d2.new_full((batch,), float(gamma))


def _check_sets(x: torch.Tensor, y: torch.Tensor, *, batched: bool) -> None:
    """Raise ValueError unless x, y are (B, N, D), (B, M, D) (or (N, D), (M, D) unbatched)."""
    ndim = 3 if batched else 2
    names = "(B, N, D) and (B, M, D)" if batched else "(N, D) and (M, D)"
    if x.ndim != ndim or y.ndim != ndim:
        raise ValueError(f"x and y must be {names}, got {tuple(x.shape)} and {tuple(y.shape)}")
    if x.shape[-1] != y.shape[-1] or (batched and x.shape[0] != y.shape[0]):
        raise ValueError(f"x and y must be {names}, got {tuple(x.shape)} and {tuple(y.shape)}")
    if x.shape[-2] == 0 or y.shape[-2] == 0 or x.shape[-1] == 0:
        raise ValueError(f"x and y must be non-empty, got {tuple(x.shape)} and {tuple(y.shape)}")


def _promote(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cast both to one floating dtype (integers become torch's default float)."""
    dtype = torch.promote_types(x.dtype, y.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    return x.to(dtype), y.to(dtype)


def mmd_rbf_batched(
    x: torch.Tensor, y: torch.Tensor, gamma: GammaSpec | torch.Tensor = None
) -> torch.Tensor:
    """Biased RBF-kernel MMD between ``x[b]`` and ``y[b]`` for every batch row, in one call.

    Steps (agiachris/sentinel:sentinel/bc/ood_detection/error_utils.py, ``compute_mmd_rbf``):

    1. ``d2``: squared distances within the pooled set ``[x; y]``, (B, N + M, N + M).
    2. ``gamma``: None gives ``1 / D`` (scikit-learn's default), ``"median"`` gives
       :func:`median_heuristic_gamma`, a float or a (B,) tensor is used as given.
    3. ``K = exp(-gamma * d2)`` (no factor 1/2), and
       ``mmd = mean(Kxx) + mean(Kyy) - 2 mean(Kxy)`` with diagonals included.

    Args:
        x: (B, N, D) float, the first set of each row.
        y: (B, M, D) float, the second set of each row.
        gamma: bandwidth choice, see step 2.

    Returns:
        (B,) float in x's promoted dtype, on x's device; >= 0 up to rounding.

    Raises:
        ValueError: on mismatched or empty shapes, or a gamma that is not > 0.

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.randn(2, 16, 3, generator=g, dtype=torch.float64)
        >>> y = torch.cat([x[:1], x[1:] + 10.0])  # row 0: same set; row 1: far apart
        >>> mmd = mmd_rbf_batched(x, y)
        >>> mmd.shape, mmd[0].item(), bool(mmd[1] > 0.5)
        (torch.Size([2]), 0.0, True)
    """
    _check_sets(x, y, batched=True)
    x, y = _promote(x, y)
    n = x.shape[-2]
    d2 = _pooled_sq_dists(x, y)
    g = _resolve_gamma(gamma, d2, num_features=x.shape[-1])
    k = torch.exp(-g[:, None, None] * d2)
    kxx = k[:, :n, :n].mean(dim=(-2, -1))
    kyy = k[:, n:, n:].mean(dim=(-2, -1))
    kxy = k[:, :n, n:].mean(dim=(-2, -1))
    return kxx + kyy - 2.0 * kxy


def mmd_rbf(
    x: np.ndarray | torch.Tensor, y: np.ndarray | torch.Tensor, gamma: GammaSpec = None
) -> float | torch.Tensor:
    """Biased RBF-kernel MMD between two sets of vectors, STAC's ``compute_mmd_rbf``.

    See :func:`mmd_rbf_batched` for the steps. NumPy (or list) input is computed in float64.

    Args:
        x: (N, D) float, numpy array or tensor.
        y: (M, D) float, numpy array or tensor.
        gamma: None for ``1 / D``, ``"median"`` for the median heuristic, or a float > 0.

    Returns:
        A python float for numpy input; a 0-d tensor if either input is a tensor.

    Raises:
        ValueError: on mismatched or empty shapes, or a gamma that is not > 0.

    Example:
        >>> import numpy as np
        >>> x = np.array([[0.0, 0.0], [1.0, 0.0]])
        >>> mmd_rbf(x, x)
        0.0
        >>> round(mmd_rbf(x, x + 100.0), 6)  # far apart: (1 + e^{-1/2}) - 2 * ~0
        1.606531
    """
    if isinstance(x, torch.Tensor) or isinstance(y, torch.Tensor):
        xt, yt = _as_tensor_pair(x, y)
        _check_sets(xt, yt, batched=False)
        return mmd_rbf_batched(xt[None], yt[None], gamma)[0]
    xt = torch.from_numpy(np.asarray(x, dtype=np.float64))
    yt = torch.from_numpy(np.asarray(y, dtype=np.float64))
    _check_sets(xt, yt, batched=False)
    return float(mmd_rbf_batched(xt[None], yt[None], gamma)[0])


def _as_tensor_pair(
    a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Make both tensors, placing a numpy operand on the tensor operand's device."""
    device = next(t.device for t in (a, b) if isinstance(t, torch.Tensor))
    at = a if isinstance(a, torch.Tensor) else torch.as_tensor(np.asarray(a), device=device)
    bt = b if isinstance(b, torch.Tensor) else torch.as_tensor(np.asarray(b), device=device)
    return at, bt


def mmd_floor(num_x: int, num_y: int, mean_kernel: float = 0.0) -> float:
    """Expected biased MMD when both sets come from one distribution: ``(1/N + 1/M)(1 - kappa)``.

    The diagonals of ``Kxx`` and ``Kyy`` are 1, so ``E mean(Kxx) = 1/N + (1 - 1/N) kappa`` while
    ``E mean(Kxy) = kappa``, where ``kappa = E k(a, a')`` over independent pairs. With
    ``mean_kernel = 0`` (a bandwidth far smaller than the spread) this is the ``2/K`` ceiling of
    the floor for ``N = M = K``.

    Args:
        num_x: N >= 1.
        num_y: M >= 1.
        mean_kernel: kappa in [0, 1].

    Returns:
        The expected score of two same-distribution sets.

    Example:
        >>> mmd_floor(8, 8)
        0.25
        >>> round(mmd_floor(40, 40, mean_kernel=float(np.exp(-0.5))), 4)  # median heuristic
        0.0197
    """
    if num_x < 1 or num_y < 1:
        raise ValueError(f"`num_x` and `num_y` must be >= 1, got {num_x} and {num_y}")
    if not 0.0 <= mean_kernel <= 1.0:
        raise ValueError(f"`mean_kernel` must be in [0, 1], got {mean_kernel}")
    return (1.0 / num_x + 1.0 / num_y) * (1.0 - mean_kernel)


def overlap_segments(
    prev_chunks: torch.Tensor,
    curr_chunks: torch.Tensor,
    n_action_steps: int,
    action_dims: Sequence[int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The parts of consecutive chunk sets that cover the same env steps, flattened.

    Args:
        prev_chunks: (B, K, H, A) float, candidates of the previous replan.
        curr_chunks: (B, K', H, A) float, candidates of this replan.
        n_action_steps: k, the steps executed between the two replans; needs ``0 < k < H``.
        action_dims: action indices to keep (STAC drops the gripper), or None for all A.

    Returns:
        ``prev_chunks[:, :, k:H, dims]`` and ``curr_chunks[:, :, 0:H-k, dims]``, each flattened
        row-major (time-major) to (B, K, (H - k) * A') and (B, K', (H - k) * A').

    Raises:
        ValueError: on mismatched shapes, ``k`` outside ``[1, H)``, or bad ``action_dims``.

    Example:
        >>> import torch
        >>> prev = torch.arange(6.0).reshape(1, 1, 3, 2)  # steps [[0, 1], [2, 3], [4, 5]]
        >>> p, c = overlap_segments(prev, prev + 10, n_action_steps=1, action_dims=[1])
        >>> p, c
        (tensor([[[3., 5.]]]), tensor([[[11., 13.]]]))
    """
    if prev_chunks.ndim != 4 or curr_chunks.ndim != 4:
        raise ValueError(
            "chunks must be (B, K, H, A), got "
            f"{tuple(prev_chunks.shape)} and {tuple(curr_chunks.shape)}"
        )
    b, _, h, a = prev_chunks.shape
    if (curr_chunks.shape[0], curr_chunks.shape[2], curr_chunks.shape[3]) != (b, h, a):
        raise ValueError(
            "prev and curr chunks must share B, H and A, got "
            f"{tuple(prev_chunks.shape)} and {tuple(curr_chunks.shape)}"
        )
    if isinstance(n_action_steps, bool) or not isinstance(n_action_steps, (int, np.integer)):
        raise TypeError(f"`n_action_steps` must be an int, got {type(n_action_steps).__name__}")
    k = int(n_action_steps)
    if not 0 < k < h:
        raise ValueError(
            f"`n_action_steps` must satisfy 0 < n_action_steps < chunk_size={h} so that the "
            f"chunks overlap, got {n_action_steps}"
        )
    prev, curr = prev_chunks[:, :, k:], curr_chunks[:, :, : h - k]
    if action_dims is not None:
        index = _action_index(action_dims, a, prev_chunks.device)
        prev, curr = prev.index_select(-1, index), curr.index_select(-1, index)
    return prev.flatten(start_dim=2), curr.flatten(start_dim=2)


def _action_index(
    action_dims: Sequence[int], action_dim: int, device: torch.device
) -> torch.Tensor:
    """Validate ``action_dims`` against A and return it as a long tensor of indices in [0, A)."""
    dims = [int(d) for d in action_dims]
    if not dims:
        raise ValueError("`action_dims` must name at least one action dimension, got []")
    if any(not -action_dim <= d < action_dim for d in dims):
        raise ValueError(f"`action_dims` must lie in [-{action_dim}, {action_dim}), got {dims}")
    positive = [d % action_dim for d in dims]
    if len(set(positive)) != len(positive):
        raise ValueError(f"`action_dims` must not repeat a dimension, got {dims}")
    return torch.tensor(positive, dtype=torch.long, device=device)


def stac_score(
    prev_chunks: np.ndarray | torch.Tensor,
    curr_chunks: np.ndarray | torch.Tensor,
    n_action_steps: int,
    gamma: GammaSpec = None,
    action_dims: Sequence[int] | None = None,
) -> float | np.ndarray | torch.Tensor:
    """STAC score of one replan: the biased MMD between the overlapping parts of two chunk sets.

    Steps (agiachris/sentinel:sentinel/bc/ood_detection/error_utils.py,
    ``compute_temporal_error`` with ``error_fn="mmd_rbf"``):

    1. :func:`overlap_segments`: ``prev[:, k:H]`` against ``curr[:, 0:H-k]``, optionally keeping
       ``action_dims`` only, each flattened to ((H - k) * A',) vectors.
    2. :func:`mmd_rbf_batched` on those segments; with ``gamma=None`` the bandwidth is
       ``1 / ((H - k) * A')``.

    Mind the floor of the biased estimator (module docstring): with K candidates a score near
    ``(2/K)(1 - kappa)`` means "consistent", and thresholds do not transfer across K.

    Args:
        prev_chunks: (K, H, A) or (B, K, H, A) float, candidates of the previous replan.
        curr_chunks: (K', H, A) or (B, K', H, A) float, candidates of this replan.
        n_action_steps: k, the env steps executed between the two replans; ``0 < k < H``.
        gamma: None for ``1 / D``, ``"median"`` for the median heuristic, or a float > 0.
        action_dims: action indices to keep, or None for all A.

    Returns:
        Torch input: a (B,) tensor, or 0-d for unbatched input. NumPy input: a (B,) float64 array,
        or a python float for unbatched input.

    Raises:
        ValueError: on mismatched shapes, ``k`` outside ``[1, H)`` or bad ``action_dims``.

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> chunks = torch.randn(4, 8, 16, 3, generator=g)  # B=4 envs, K=8, H=16, A=3
        >>> shifted = torch.roll(chunks, shifts=-4, dims=2)  # the same plans, 4 steps later
        >>> stac_score(chunks, shifted, n_action_steps=4)
        tensor([0., 0., 0., 0.])
        >>> stac_score(chunks, shifted + 3.0, n_action_steps=4, action_dims=[0, 1]).shape
        torch.Size([4])
    """
    is_torch = isinstance(prev_chunks, torch.Tensor) or isinstance(curr_chunks, torch.Tensor)
    if is_torch:
        prev, curr = _as_tensor_pair(prev_chunks, curr_chunks)
    else:
        prev = torch.from_numpy(np.asarray(prev_chunks, dtype=np.float64))
        curr = torch.from_numpy(np.asarray(curr_chunks, dtype=np.float64))
    if prev.ndim != curr.ndim or prev.ndim not in (3, 4):
        raise ValueError(
            "chunks must both be (K, H, A) or both (B, K, H, A), got "
            f"{tuple(prev.shape)} and {tuple(curr.shape)}"
        )
    unbatched = prev.ndim == 3
    if unbatched:
        prev, curr = prev[None], curr[None]
    x, y = overlap_segments(prev, curr, n_action_steps, action_dims)
    # Argument order as the reference, error_fn(curr, prev); the MMD is symmetric anyway.
    score = mmd_rbf_batched(y, x, gamma)
    if unbatched:
        return score[0] if is_torch else float(score[0])
    return score if is_torch else score.numpy()
