"""Action normalisation outside the model: metres <-> the head's unit range."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ActionNormalizer:
    """``(x, y, yaw_dx, yaw_dy)``: positions divided by ``position_scale``; headings unchanged on the
    way in and re-normalised to unit length on the way out (samples are only approximately unit)."""

    position_scale: float = 2.0

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        out = actions.clone()
        out[..., :2] = out[..., :2] / self.position_scale
        return out

    def unnormalize(self, actions: torch.Tensor) -> torch.Tensor:
        out = actions.clone()
        out[..., :2] = out[..., :2] * self.position_scale
        head = out[..., 2:4]
        n = head.norm(dim=-1, keepdim=True)
        out[..., 2:4] = torch.where(n > 1e-6, head / n.clamp_min(1e-6), torch.tensor([1.0, 0.0], dtype=out.dtype))
        return out


def representative_index(samples: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """The medoid of each row's samples: the index of the sample whose positions are closest, in
    summed L2 distance over the (valid) steps, to all other samples of the row.

    Shapes: ``samples`` (B, N, H, 4); ``mask`` (B, H) or None; returns (B,) long. The medoid is an
    actual sample (unlike the mean, it cannot average a left and a right mode into a collision)."""
    pos = samples[..., :2]  # (B, N, H, 2)
    d = (pos[:, :, None] - pos[:, None]).norm(dim=-1)  # (B, N, N, H)
    if mask is not None:
        d = d * mask[:, None, None, :].to(d.dtype)
    return d.sum(-1).sum(-1).argmin(-1)
