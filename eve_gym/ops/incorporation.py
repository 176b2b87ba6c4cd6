"""Incorporators that turn the base chunk and the aggregated reference into the executed chunk.

Pure functions on (B, H, A) tensors; ``mask`` (B, H, A) bool marks the entries the reference
defines (a primitive defines only some dimensions). The guided incorporator lives in the policy
(``ChunkPolicy.guided_sample``) because it re-runs the denoiser; these are the ablation baselines.
"""
from __future__ import annotations

import torch

__all__ = ["average", "override", "select_nearest", "masked_rms", "shift_reference", "extend_reference"]


def _mask(reference: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    return torch.ones_like(reference, dtype=torch.bool) if mask is None else mask.bool()


def masked_rms(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """RMS of a - b over the masked entries of the last two dims: (..., H, A) -> (...).

    Example:
        >>> masked_rms(torch.ones(1, 2, 2), torch.zeros(1, 2, 2)).tolist()
        [1.0]
    """
    m = torch.ones_like(a) if mask is None else mask.to(a.dtype).expand_as(a)
    return ((a - b).pow(2) * m).sum((-2, -1)).div(m.sum((-2, -1)).clamp_min(1)).sqrt()


def average(nominal: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor | None = None,
            weight: float = 0.5) -> torch.Tensor:
    """(1 - w) nominal + w reference on the masked entries; nominal elsewhere.

    Example:
        >>> average(torch.zeros(1, 1, 2), torch.ones(1, 1, 2), weight=0.25).tolist()
        [[[0.25, 0.25]]]
    """
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"`weight` must be in [0, 1], got {weight}")
    m = _mask(reference, mask)
    return torch.where(m, (1 - weight) * nominal + weight * reference, nominal)


def override(nominal: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Executes the reference where it is defined (the nominal chunk elsewhere).

    Example:
        >>> override(torch.zeros(1, 1, 2), torch.ones(1, 1, 2)).tolist()
        [[[1.0, 1.0]]]
    """
    return torch.where(_mask(reference, mask), reference, nominal)


def select_nearest(candidates: torch.Tensor, reference: torch.Tensor,
                   mask: torch.Tensor | None = None) -> torch.Tensor:
    """Index (B,) of the candidate (B, K, H, A) nearest the reference (B, H, A) in masked RMS.

    The best-of-N mechanism of RoboMonkey / V-GPS: the executed chunk stays on the policy's support.

    Example:
        >>> c = torch.stack([torch.zeros(2, 1), torch.ones(2, 1)])[None]
        >>> select_nearest(c, torch.full((1, 2, 1), 0.9)).tolist()
        [1]
    """
    m = None if mask is None else mask[:, None]
    return masked_rms(candidates, reference[:, None], m).argmin(dim=1)


def shift_reference(reference: torch.Tensor, mask: torch.Tensor, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The reference (B, H, A) and its mask as seen ``steps`` env steps later (reference hold).

    Row ``r`` of a chunk sampled ``steps`` steps later is meant for the same time as row
    ``r + steps`` of this one, so rows ``[steps, H)`` move to ``[0, H - steps)``; the last
    ``steps`` rows become undefined (mask False, reference NaN). ``steps >= H`` leaves nothing.
    Exact for per-step delta actions and absolute targets alike (nothing is re-anchored).

    Example:
        >>> ref, m = shift_reference(torch.arange(4.).reshape(1, 4, 1), torch.ones(1, 4, 1, dtype=torch.bool), 3)
        >>> ref[0, :, 0].tolist()[:1], m[0, :, 0].tolist()
        ([3.0], [True, False, False, False])
    """
    if steps < 0:
        raise ValueError(f"`steps` must be >= 0, got {steps}")
    h = reference.shape[-2]
    out = torch.full_like(reference, float("nan"))
    keep = torch.zeros_like(mask, dtype=torch.bool)
    if steps < h:
        out[..., : h - steps, :] = reference[..., steps:, :]
        keep[..., : h - steps, :] = mask[..., steps:, :].bool()
    return out, keep


def extend_reference(candidates: torch.Tensor, reference: torch.Tensor,
                     mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A held reference (B, H, A) grown back to full length from the fresh candidates (B, K, H, A).

    A shifted answer (:func:`shift_reference`) keeps only its first ``H - steps`` rows; after
    ``H / steps - 1`` replans nothing is left to guide with. Here its own rows stay as they are and
    the rows it lacks come from the candidate nearest it (:func:`select_nearest` on ``mask``): the
    policy's own continuation of what the verifier chose, sampled at the new observation. The mask
    keeps the answer's dimensions (those its rows define) over all H rows, so a primitive that fixes
    only some dimensions still fixes only those. A row whose mask is empty comes back unchanged.

    Example:
        >>> c = torch.stack([torch.zeros(3, 1), torch.tensor([[1.5], [2.5], [3.5]])])[None]  # K = 2, H = 3
        >>> ref, m = shift_reference(torch.arange(0.0, 3.0).reshape(1, 3, 1), torch.ones(1, 3, 1, dtype=torch.bool), 1)
        >>> z, zm = extend_reference(c, ref, m)
        >>> z[0, :, 0].tolist(), zm[0, :, 0].tolist()
        ([1.0, 2.0, 3.5], [True, True, True])
    """
    m = mask.bool()
    has = m.flatten(1).any(1)
    out, keep = reference.clone(), m.clone()
    if not bool(has.any()):
        return out, keep
    idx = has.nonzero().reshape(-1)
    pick = select_nearest(candidates[idx], reference[idx].nan_to_num(0.0), m[idx])
    nearest = candidates[idx, pick].to(reference.dtype)
    out[idx] = torch.where(m[idx], reference[idx], nearest)
    dims = m[idx].any(dim=-2, keepdim=True)  # (n, 1, A): the dimensions the answer defines
    keep[idx] = dims.expand(-1, reference.shape[-2], -1)
    return out, keep
