"""Language-side losses (paper Supplement A.5).

``L_lang = L_tok + format_weight * L_format + margin_weight * L_margin`` where

* ``L_tok``: mean next-token cross-entropy over the supervised span (labels != -100);
* ``L_format``: cross-entropy at the boundary tokens only, B_S weighted ``start_weight`` and E_S
  ``end_weight`` (a weighted mean), which upweights the format the action branch parses;
* ``L_margin``: at the position that must emit B_S, ``relu(margin - (logit[B_S] - max other logit))``
  averaged over the batch: B_S has to beat every competing token by ``margin``.

With one B_S and one E_S per sample (teacher forcing) the format and margin terms weigh every
sample equally. All weights are plain attributes of :class:`LanguageLossWeights`, so a schedule can set them at every
step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from aqf.model.sequence import IGNORE


@dataclass
class LanguageLossWeights:
    format_weight: float = 0.0
    start_weight: float = 1.0
    end_weight: float = 1.0
    margin_weight: float = 0.0
    margin: float = 1.0


@dataclass
class LanguageLoss:
    total: torch.Tensor
    token: torch.Tensor
    format: torch.Tensor
    margin: torch.Tensor


def language_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    instr_start: int,
    instr_end: int,
    w: LanguageLossWeights | None = None,
    reduction: str = "token",
) -> LanguageLoss:
    """``logits`` (B, T, V) and ``labels`` (B, T) unshifted (position t predicts labels[t + 1]).

    ``reduction="token"`` averages ``L_tok`` over all supervised tokens of the batch; ``"sample"``
    averages each sample's tokens first, then the samples (so a batch split across processes or
    accumulation steps gives the same loss as the whole batch)."""
    if reduction not in ("token", "sample"):
        raise ValueError(f"reduction must be 'token' or 'sample', got {reduction!r}")
    w = w or LanguageLossWeights()
    lg = logits[:, :-1].float()
    tg = labels[:, 1:]
    valid = tg != IGNORE
    zero = lg.sum() * 0.0
    if not valid.any():
        return LanguageLoss(zero, zero, zero, zero)
    ce = F.cross_entropy(lg.reshape(-1, lg.shape[-1]), tg.clamp_min(0).reshape(-1), reduction="none").view_as(tg)
    if reduction == "token":
        token = ce[valid].mean()
    else:
        v = valid.to(ce.dtype)
        token = ((ce * v).sum(1) / v.sum(1).clamp_min(1.0)).mean()
    fmt = zero
    if w.format_weight:
        ws = (tg == instr_start).float() * w.start_weight + (tg == instr_end).float() * w.end_weight
        if ws.sum() > 0:
            fmt = (ce * ws).sum() / ws.sum()
    mar = zero
    if w.margin_weight:
        at = tg == instr_start
        if at.any():
            lz = lg[at]  # (K, V) logits where B_S must come next
            target = lz[:, instr_start]
            other = lz.clone()
            other[:, instr_start] = float("-inf")
            mar = F.relu(w.margin - (target - other.max(-1).values)).mean()
    total = token + w.format_weight * fmt + w.margin_weight * mar
    return LanguageLoss(total, token.detach(), fmt.detach(), mar.detach())
