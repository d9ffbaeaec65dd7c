"""The conditional denoiser: a 1D temporal U-Net with FiLM conditioning (Chi et al., Diffusion
Policy, ``ConditionalUnet1D``), sized for an 8-step chunk."""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * -(math.log(10000.0) / max(1, half - 1)))
        arg = t.float()[:, None] * freq[None]
        return torch.cat([arg.sin(), arg.cos()], -1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias between them (FiLM)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block0 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block1 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.block0(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.block1(scale * out + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """``eps = f(x_tau, tau, c)``: x (B, H, A) noised chunk, tau (B,) diffusion steps, c (B, cond_dim).

    Levels ``down_dims``; every level but the last halves the time axis."""

    def __init__(self, action_dim: int, cond_dim: int, down_dims: tuple[int, ...] = (64, 128, 256),
                 kernel: int = 3, groups: int = 8, step_embed_dim: int = 64) -> None:
        super().__init__()
        self.step_embed = nn.Sequential(SinusoidalStepEmbedding(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
                                        nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        c = step_embed_dim + cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([FiLMResidualBlock(a, b, c, kernel, groups), FiLMResidualBlock(b, b, c, kernel, groups),
                                            nn.Identity() if last else nn.Conv1d(b, b, 3, stride=2, padding=1)]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([FiLMResidualBlock(mid, mid, c, kernel, groups), FiLMResidualBlock(mid, mid, c, kernel, groups)])
        self.up = nn.ModuleList()
        for i, (a, b) in enumerate(reversed(pairs[1:])):
            self.up.append(nn.ModuleList([FiLMResidualBlock(2 * b, a, c, kernel, groups), FiLMResidualBlock(a, a, c, kernel, groups),
                                          nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel, groups), nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, x: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        g = torch.cat([self.step_embed(timesteps), cond], -1)
        h = x.transpose(1, 2)                                   # (B, A, H)
        skips = []
        for res0, res1, down in self.down:
            h = res1(res0(h, g), g)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, g)
        for res0, res1, up in self.up:
            h = torch.cat([h, skips.pop()], 1)
            h = up(res1(res0(h, g), g))
        return self.final(h).transpose(1, 2)
