"""Attention blocks shared by the interfaces: pre-norm residual attention and feed-forward."""

from __future__ import annotations

import torch
from torch import nn


class FeedForward(nn.Module):
    """``x + FFN(LN(x))`` with a GELU MLP of width ``ffn_mult * d``."""

    def __init__(self, d: int, ffn_mult: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.net = nn.Sequential(nn.Linear(d, ffn_mult * d), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_mult * d, d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(self.norm(x))


class AttentionBlock(nn.Module):
    """Pre-norm residual multi-head attention: ``q + Attn(LN(q), LN(kv), LN(kv))``.

    ``kv=None`` is self-attention over ``q``. ``kv_mask`` (B, N_kv) is True on real entries.
    ``need_weights=True`` also returns the head-averaged weights (B, N_q, N_kv) for analysis."""

    def __init__(self, d: int, num_heads: int, dropout: float, cross: bool) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d) if cross else None
        self.attn = nn.MultiheadAttention(d, num_heads, dropout=dropout, batch_first=True)

    def forward(
        self,
        q: torch.Tensor,
        kv: torch.Tensor | None = None,
        kv_mask: torch.Tensor | None = None,
        need_weights: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        qn = self.norm_q(q)
        kvn = qn if kv is None else self.norm_kv(kv)
        pad = None if kv_mask is None else ~kv_mask.bool()
        out, w = self.attn(qn, kvn, kvn, key_padding_mask=pad, need_weights=need_weights, average_attn_weights=True)
        return q + out, w


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over dim 1 of ``x`` (B, N, D) where ``mask`` (B, N) is True; rows without entries give 0."""
    m = mask.to(x.dtype).unsqueeze(-1)
    return (x * m).sum(1) / m.sum(1).clamp_min(1.0)


def grid_sincos_features(image_grid: torch.Tensor, n_tokens: int, num_frequencies: int) -> torch.Tensor:
    """(B, n_tokens, 4 * num_frequencies) sine-cosine features of each visual token's place in its
    image: token k of a (rows, cols) merged grid (row-major) sits at the normalised centre
    ``((k // cols + 0.5) / rows, (k % cols + 0.5) / cols)``; each coordinate ``u`` gives
    ``sin(pi 2^f u)`` for f < ``num_frequencies``, then the cosines (row first, then column).
    Tokens past ``rows * cols`` (padding) get zeros. ``image_grid``: (B, 2) long."""
    grid = image_grid.to(torch.float32)
    rows, cols = grid[:, :1], grid[:, 1:]  # (B, 1)
    k = torch.arange(n_tokens, device=image_grid.device, dtype=torch.float32).unsqueeze(0)  # (1, N)
    r = (torch.div(k, cols, rounding_mode="floor") + 0.5) / rows
    c = (torch.remainder(k, cols) + 0.5) / cols
    freqs = torch.pi * 2.0 ** torch.arange(num_frequencies, device=image_grid.device, dtype=torch.float32)
    ang = torch.stack([r, c], -1).unsqueeze(-1) * freqs  # (B, N, 2, F)
    feats = torch.cat([ang.sin(), ang.cos()], -1).flatten(2)  # (B, N, 4F)
    real = k < rows * cols  # (B, N)
    return feats * real.unsqueeze(-1)


class ImagePositionEncoding(nn.Module):
    """A learned linear map of :func:`grid_sincos_features` to the interface width, added to the
    projected image tokens. Why: the tiny vision tower's merged tokens carry their row but hardly
    their column (a linear probe reads the column from a token's content in 30% of cases, chance
    20%, row 77%; docs/results/position), and both interfaces are permutation-invariant over
    the image tokens, so without it no interface can tell an object on the left from one on the
    right. Resolution-free: positions are normalised to the image."""

    def __init__(self, d: int, num_frequencies: int = 4) -> None:
        super().__init__()
        self.num_frequencies = num_frequencies
        self.proj = nn.Linear(4 * num_frequencies, d)

    def forward(self, image_grid: torch.Tensor, n_tokens: int) -> torch.Tensor:
        """(B, n_tokens, d) from ``image_grid`` (B, 2)."""
        feats = grid_sincos_features(image_grid, n_tokens, self.num_frequencies)
        return self.proj(feats.to(self.proj.weight.dtype))
