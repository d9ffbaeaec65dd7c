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
