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
        freq = torch.exp(
            torch.arange(half, device=t.device, dtype=torch.float32) * -(math.log(10000.0) / max(1, half - 1))
        )
        arg = t.float()[:, None] * freq[None]
        return torch.cat([arg.sin(), arg.cos()], -1)


def _takes_matmul(conv: nn.Module, x: torch.Tensor) -> bool:
    """Whether a :class:`Conv1d` / :class:`ConvTranspose1d` call takes its matrix-multiply path:
    a gradient-free CPU batch of fewer than ``matmul_below`` rows, plain (ungrouped, undilated,
    zero-padded) convolution."""
    return (
        x.shape[0] < conv.matmul_below
        and not torch.is_grad_enabled()
        and x.device.type == "cpu"
        and conv.groups == 1
        and conv.dilation[0] == 1
        and conv.padding_mode == "zeros"
    )


class Conv1d(nn.Conv1d):
    """``nn.Conv1d`` (same parameters and state-dict keys) that computes small gradient-free CPU
    batches - one robot's 8 samples - as one matrix multiply (unfold + addmm). On a 2-core CPU torch's
    convolution kernels cost 30-200 us per call at these sizes (length <= 8), mostly fixed cost; the
    multiply is 1.3-3x faster per call and agrees to ~1e-6. Training (gradients on) and batches of
    ``matmul_below`` rows or more take the standard kernels. ``aqf bench inference`` measures both
    (variant ``conv=torch``)."""

    def __init__(self, *args, matmul_below: int = 0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.matmul_below = int(matmul_below)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not _takes_matmul(self, x):
            return super().forward(x)
        B, C, _ = x.shape
        C_out, _, K = self.weight.shape
        p = int(self.padding[0])
        cols = nn.functional.pad(x, (p, p)).unfold(2, K, self.stride[0])  # (B, C, L_out, K), a view
        L_out = cols.shape[2]
        cols = cols.permute(0, 2, 1, 3).reshape(B * L_out, C * K)
        w = self.weight.reshape(C_out, C * K).t()
        y = torch.addmm(self.bias, cols, w) if self.bias is not None else cols @ w
        return y.view(B, L_out, C_out).permute(0, 2, 1)


class ConvTranspose1d(nn.ConvTranspose1d):
    """``nn.ConvTranspose1d`` (same parameters and state-dict keys) that computes small
    gradient-free CPU batches as one matrix multiply followed by an overlap-add (``fold``), like
    :class:`Conv1d`. torch's transposed-convolution kernel costs about 150 us per call at these
    sizes inside the compiled denoiser, 2 of its ~50 kernels but 15% of its time; the multiply
    agrees to ~1e-6. Training and batches of ``matmul_below`` rows or more take torch's kernel."""

    def __init__(self, *args, matmul_below: int = 0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.matmul_below = int(matmul_below)

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        if output_size is not None or self.output_padding[0] != 0 or not _takes_matmul(self, x):
            return super().forward(x, output_size)
        B, C, L = x.shape
        _, C_out, K = self.weight.shape
        s, p = self.stride[0], self.padding[0]
        cols = x.transpose(1, 2).reshape(B * L, C) @ self.weight.reshape(C, C_out * K)  # (B * L, C_out * K)
        cols = cols.view(B, L, C_out * K).transpose(1, 2)  # (B, C_out * K, L)
        full = (L - 1) * s + K
        y = nn.functional.fold(cols, (1, full), (1, K), stride=(1, s))[:, :, 0, p : full - p]  # (B, C_out, L_out)
        return y + self.bias[None, :, None] if self.bias is not None else y


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int, matmul_below: int = 0) -> None:
        super().__init__(
            Conv1d(c_in, c_out, kernel, padding=kernel // 2, matmul_below=matmul_below),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias between them (FiLM)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int, matmul_below: int = 0) -> None:
        super().__init__()
        self.block0 = Conv1dBlock(c_in, c_out, kernel, groups, matmul_below)
        self.block1 = Conv1dBlock(c_out, c_out, kernel, groups, matmul_below)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = Conv1d(c_in, c_out, 1, matmul_below=matmul_below) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.block0(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.block1(scale * out + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """``eps = f(x_tau, tau, c)``: x (B, H, A) noised chunk, tau (B,) diffusion steps, c (B, cond_dim).

    Levels ``down_dims``; every level but the last halves the time axis. ``matmul_below``: see
    :class:`Conv1d` (0 = torch's convolution kernels always)."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...] = (64, 128, 256),
        kernel: int = 3,
        groups: int = 8,
        step_embed_dim: int = 64,
        matmul_below: int = 0,
    ) -> None:
        super().__init__()
        self.step_embed = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        c = step_embed_dim + cond_dim
        mb = matmul_below
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResidualBlock(a, b, c, kernel, groups, mb),
                        FiLMResidualBlock(b, b, c, kernel, groups, mb),
                        nn.Identity() if last else Conv1d(b, b, 3, stride=2, padding=1, matmul_below=mb),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [FiLMResidualBlock(mid, mid, c, kernel, groups, mb), FiLMResidualBlock(mid, mid, c, kernel, groups, mb)]
        )
        self.up = nn.ModuleList()
        for i, (a, b) in enumerate(reversed(pairs[1:])):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResidualBlock(2 * b, a, c, kernel, groups, mb),
                        FiLMResidualBlock(a, a, c, kernel, groups, mb),
                        ConvTranspose1d(a, a, 4, stride=2, padding=1, matmul_below=mb),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel, groups, mb),
            Conv1d(down_dims[0], action_dim, 1, matmul_below=mb),
        )

    def forward(self, x: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        g = torch.cat([self.step_embed(timesteps), cond], -1)
        h = x.transpose(1, 2)  # (B, A, H)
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
