"""Min-max normalisation to [-1, 1] with a floor on each range."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["MinMaxNormalizer"]


class MinMaxNormalizer(nn.Module):
    """Maps x to 2 (x - min) / range - 1, with range floored at ``min_range``.

    The floor matters: a near-constant observation dimension (range ~1e-4) would otherwise be
    magnified ~1000x and dominate the conditioning (measured in FINDINGS.md, pilot 2).

    Example:
        >>> n = MinMaxNormalizer.fit(torch.tensor([[0.0, 1.0], [2.0, 1.0]]), min_range=0.05)
        >>> n.normalize(torch.tensor([[1.0, 1.0]]))
        tensor([[0., 0.]])
        >>> n.unnormalize(n.normalize(torch.tensor([[2.0, 1.0]])))
        tensor([[2., 1.]])
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("low", low.float().clone())
        self.register_buffer("high", high.float().clone())

    @classmethod
    def fit(cls, data: torch.Tensor, min_range: float = 0.0) -> MinMaxNormalizer:
        """Fits on (N, D) data; ranges below ``min_range`` are widened symmetrically."""
        lo = data.min(dim=0).values.float()
        hi = data.max(dim=0).values.float()
        pad = torch.clamp(min_range - (hi - lo), min=0.0) / 2
        return cls(lo - pad, hi + pad)

    @property
    def scale(self) -> torch.Tensor:
        return (self.high - self.low).clamp_min(1e-8) / 2

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.low) / self.scale - 1.0

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x + 1.0) * self.scale + self.low
