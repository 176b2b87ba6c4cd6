"""1D temporal UNet with FiLM conditioning (Chi et al., Diffusion Policy; ManiSkill's DP baseline)."""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["ConditionalUnet1D"]


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=x.device) * -(math.log(10000) / (half - 1)))
        emb = x.float()[:, None] * freq[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                         nn.GroupNorm(n_groups, c_out), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with a FiLM (scale and bias) from the condition in between."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.block0 = Conv1dBlock(c_in, c_out, kernel, n_groups)
        self.block1 = Conv1dBlock(c_out, c_out, kernel, n_groups)
        self.cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.block0(x)
        scale, bias = self.cond(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.block1(scale * out + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Noise (or velocity) predictor over (N, H, A) chunks, conditioned on a global vector.

    Args:
        action_dim: A.
        global_cond_dim: size of the flattened observation condition.
        down_dims: channels per level; H must be divisible by 2 ** (len(down_dims) - 1).
        step_embed_dim: sinusoidal embedding size of the diffusion step / flow time.
        kernel_size, n_groups: conv kernel and GroupNorm groups.

    Example:
        >>> net = ConditionalUnet1D(4, 10, down_dims=(16, 32), step_embed_dim=16)
        >>> net(torch.zeros(3, 8, 4), torch.zeros(3), torch.zeros(3, 10)).shape
        torch.Size([3, 8, 4])
    """

    def __init__(self, action_dim: int, global_cond_dim: int, *, down_dims=(64, 128, 256),
                 step_embed_dim: int = 64, kernel_size: int = 5, n_groups: int = 8) -> None:
        super().__init__()
        dims = [action_dim, *down_dims]
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond_dim = step_embed_dim + global_cond_dim
        block = lambda i, o: ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups)  # noqa: E731
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(dims) - 2
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out),
                                            nn.Conv1d(c_out, c_out, 3, 2, 1) if not last else nn.Identity()]))
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        rev = list(zip(dims[1:], dims[2:]))[::-1]
        for c_out, c_in in rev:  # every decoder level undoes one encoder downsampling
            self.up.append(nn.ModuleList([block(2 * c_in, c_out), block(c_out, c_out),
                                          nn.ConvTranspose1d(c_out, c_out, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(dims[1], dims[1], kernel_size, n_groups),
                                   nn.Conv1d(dims[1], action_dim, 1))
        self.levels = len(down_dims)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """sample (N, H, A), timestep (N,) or scalar, global_cond (N, C) -> (N, H, A)."""
        x = sample.transpose(1, 2)
        t = timestep if torch.is_tensor(timestep) else torch.tensor([timestep], device=x.device)
        t = t.reshape(-1).expand(x.shape[0]) if t.numel() == 1 else t
        cond = torch.cat([self.step_encoder(t), global_cond], dim=-1)
        skips = []
        for res0, res1, down in self.down:
            x = res1(res0(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, cond)
        for res0, res1, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res1(res0(x, cond), cond))
        return self.final(x).transpose(1, 2)
