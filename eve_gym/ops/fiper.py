"""FIPER's two failure scores (Römer et al., NeurIPS 2025, arXiv 2510.09459), from the paper's description.

FIPER alarms when two scores, each calibrated conformally on successful nominal rollouts and aggregated over a
short window of replans, are both above their thresholds (docs/results.md; /work/shared/REFERENCE-NOTES.md §7):

1. **ACE**, action-chunk entropy: an entropy estimate of the K chunks sampled for the *same* observation (one
   replan, no wait for the next). The paper asks for an estimator that respects multi-modal action
   distributions; the one here is the Kozachenko-Leonenko k-nearest-neighbour estimator (our choice: FIPER's
   code was not reachable, so this follows the paper, not the code). Unlike the covariance trace
   (:func:`eve_gym.ops.triggers.chunk_dispersion`), it scores two tight modes far apart as low entropy.
2. **RND-OE**, observation novelty by random network distillation in the policy's observation-embedding space:
   a predictor trained to match a fixed, randomly initialised target network on the embeddings of the training
   observations; its squared prediction error on a new embedding is the novelty score.

The scores are pure functions of tensors; the networks are plain ``torch.nn`` modules built from a seed.
Calibration (``eve_gym.eval.trigger_calibration.conformal_threshold``) happens at the eval boundary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from eve_gym.ops.triggers import chunk_features

__all__ = [
    "action_chunk_entropy",
    "fiper_alarm",
    "fit_rnd",
    "rnd_networks",
    "rnd_score",
    "windowed_mean",
]


def action_chunk_entropy(
    chunks: torch.Tensor,
    *,
    rows: slice | None = None,
    action_dims: Sequence[int] | None = None,
    k: int = 1,
    eps: float = 1e-12,
) -> torch.Tensor:
    """Differential entropy (nats) of the K candidates of one replan, Kozachenko-Leonenko k-NN estimate.

    Steps (Kozachenko & Leonenko 1987; Kraskov, Stögbauer & Grassberger 2004, eq. 20):

    1. Flatten each candidate's rows ``rows`` and dims ``action_dims`` to a vector x_i in R^d.
    2. r_i = Euclidean distance from x_i to its k-th nearest other candidate (floored at ``eps``).
    3. H = psi(K) - psi(k) + log V_d + (d / K) sum_i log r_i, with V_d = pi^(d/2) / Gamma(d/2 + 1) the volume of
       the unit d-ball.

    Scaling every candidate by c adds d log c exactly; a set concentrated in a few tight modes scores low
    however far apart the modes are (the multi-modality FIPER's ACE is built to respect).

    Args:
        chunks: (B, K, H, A) float candidates.
        rows: chunk rows to compare (e.g. the ones about to be executed); None = all H rows.
        action_dims: action dims to keep (e.g. all but the gripper); None = all.
        k: which neighbour, 1 <= k < K.
        eps: floor of the neighbour distance (identical candidates would give log 0).

    Returns:
        (B,) float32 entropy estimates, in nats.

    Raises:
        ValueError: if ``chunks`` is not 4-D or ``k`` is not in [1, K).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.randn(1, 400, 1, 2, generator=g)
        >>> h = action_chunk_entropy(x)  # N(0, I_2): 1 + log(2 pi) = 2.84 nats
        >>> bool(abs(float(h[0]) - (1 + math.log(2 * math.pi))) < 0.2)
        True
        >>> bool(abs(float(action_chunk_entropy(2 * x)[0] - h[0]) - 2 * math.log(2)) < 1e-4)  # + d log 2
        True
    """
    x = chunk_features(chunks, rows=rows, action_dims=action_dims)
    b, n = x.shape[:2]
    if not 1 <= k < n:
        raise ValueError(f"`k` must be in [1, K) with K = {n} candidates, got {k}")
    d = x.shape[-1]
    dist = torch.cdist(x, x)
    dist.diagonal(dim1=1, dim2=2).fill_(float("inf"))  # a candidate is not its own neighbour
    r = dist.kthvalue(k, dim=-1).values.clamp_min(eps)
    log_vd = (d / 2) * math.log(math.pi) - math.lgamma(d / 2 + 1)
    psi = torch.special.digamma
    h = psi(torch.tensor(float(n), dtype=torch.float64)) - psi(torch.tensor(float(k), dtype=torch.float64))
    return (h + log_vd + d * r.log().mean(dim=-1)).float()


def rnd_networks(in_dim: int, *, hidden: int = 64, out_dim: int = 32, seed: int = 0) -> tuple[nn.Module, nn.Module]:
    """The fixed random target and the trainable predictor of random network distillation (Burda et al. 2019).

    Both are two-layer MLPs from the policy's observation embedding (``in_dim``) to ``out_dim`` features, drawn
    from one seeded generator (target first), so the same seed gives the same pair. The target's parameters do
    not require gradients.

    Example:
        >>> t, p = rnd_networks(5, seed=1)
        >>> t2, _ = rnd_networks(5, seed=1)
        >>> all(torch.equal(a, b) for a, b in zip(t.parameters(), t2.parameters()))
        True
        >>> any(q.requires_grad for q in t.parameters()), all(q.requires_grad for q in p.parameters())
        (False, True)
    """
    if in_dim < 1 or hidden < 1 or out_dim < 1:
        raise ValueError(f"`in_dim`, `hidden`, `out_dim` must be >= 1, got {in_dim}, {hidden}, {out_dim}")
    g = torch.Generator().manual_seed(int(seed))

    def mlp() -> nn.Sequential:
        net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))
        with torch.no_grad():
            for lin in (net[0], net[2]):
                bound = 1.0 / math.sqrt(lin.in_features)
                lin.weight.uniform_(-bound, bound, generator=g)
                lin.bias.uniform_(-bound, bound, generator=g)
        return net

    target, predictor = mlp(), mlp()
    target.requires_grad_(False)
    return target, predictor


def rnd_score(target: nn.Module, predictor: nn.Module, embeddings: torch.Tensor) -> torch.Tensor:
    """RND novelty: the mean squared error between predictor and target features, per embedding.

    Args:
        embeddings: (B, D) float, the policy's observation embeddings.

    Returns:
        (B,) float, >= 0; low on observations like the ones the predictor was fitted on.
    """
    e = torch.as_tensor(embeddings).float()
    if e.ndim != 2:
        raise ValueError(f"`embeddings` must be (B, D), got {tuple(e.shape)}")
    with torch.no_grad():
        return (predictor(e) - target(e)).pow(2).mean(dim=-1)


def fit_rnd(
    target: nn.Module,
    predictor: nn.Module,
    embeddings: torch.Tensor,
    *,
    steps: int = 500,
    lr: float = 1e-3,
    batch_size: int = 256,
    seed: int = 0,
) -> list[float]:
    """Fits ``predictor`` to ``target`` on the training observations' embeddings (N, D), Adam, seeded batches.

    Returns:
        The loss of every step (the last one is the fitted predictor's training error).
    """
    e = torch.as_tensor(embeddings).float()
    if e.ndim != 2 or e.shape[0] < 1:
        raise ValueError(f"`embeddings` must be (N, D) with N >= 1, got {tuple(e.shape)}")
    if steps < 1 or batch_size < 1 or not lr > 0:
        raise ValueError(f"`steps`, `batch_size` must be >= 1 and `lr` > 0, got {steps}, {batch_size}, {lr}")
    g = torch.Generator().manual_seed(int(seed))
    opt = torch.optim.Adam(predictor.parameters(), lr=lr)
    with torch.no_grad():
        goal = target(e)
    losses = []
    for _ in range(steps):
        idx = torch.randint(0, e.shape[0], (min(batch_size, e.shape[0]),), generator=g)
        loss = (predictor(e[idx]) - goal[idx]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def windowed_mean(history: torch.Tensor, window: int) -> torch.Tensor:
    """Mean of the last ``window`` finite scores of each row of ``history`` (B, T); NaN where none is finite.

    FIPER aggregates each score over a short sliding window of replans before comparing it with its threshold.

    Example:
        >>> windowed_mean(torch.tensor([[1.0, 2.0, 3.0], [4.0, float("nan"), float("nan")]]), 2)
        tensor([2.5000, 4.0000])
    """
    h = torch.as_tensor(history).float()
    if h.ndim != 2:
        raise ValueError(f"`history` must be (B, T), got {tuple(h.shape)}")
    if window < 1:
        raise ValueError(f"`window` must be >= 1, got {window}")
    finite = torch.isfinite(h)
    # rank of each finite entry counted from the newest one: keep ranks < window
    rank = finite.flip(-1).cumsum(-1).flip(-1) - 1
    keep = finite & (rank < window)
    total = torch.where(keep, h, torch.zeros_like(h)).sum(-1)
    count = keep.sum(-1)
    return torch.where(count > 0, total / count.clamp_min(1), torch.full_like(total, float("nan")))


def fiper_alarm(
    ace_history: torch.Tensor,
    rnd_history: torch.Tensor,
    ace_threshold: float,
    rnd_threshold: float,
    window: int,
) -> torch.Tensor:
    """FIPER's alarm: both windowed scores at or above their (conformal) thresholds.

    Args:
        ace_history, rnd_history: (B, T) float, this episode's per-replan scores so far (NaN = not scored).
        ace_threshold, rnd_threshold: the calibrated thresholds (``inf`` never alarms).
        window: replans each score is averaged over.

    Returns:
        (B,) bool.

    Example:
        >>> ace = torch.tensor([[0.0, 5.0, 5.0], [5.0, 5.0, 5.0]])
        >>> rnd = torch.tensor([[9.0, 9.0, 9.0], [0.0, 0.0, 6.0]])
        >>> fiper_alarm(ace, rnd, 4.0, 4.0, window=2).tolist()  # row 1: novelty 6 once, window mean 3 < 4
        [True, False]
    """
    a, r = windowed_mean(ace_history, window), windowed_mean(rnd_history, window)
    return (a >= ace_threshold) & (r >= rnd_threshold)
