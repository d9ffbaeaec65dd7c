"""A frozen vision tower's outputs, computed once per distinct frame.

Why: with the tower frozen (the tiny and study presets' VL phase, ``train.backbone.vision_lr_scale
= 0``) every training step recomputed the same features for frames it had seen before; the tower's
forward was 0.16-0.36 s of a 0.6 s batch-32 step on the 2-core CPU (measured 2026-12-24), and the
VL phase sees each training frame ~9 times. The features go to the language model through
Qwen2.5-VL's own ``mm_encoder_outputs`` argument, so the model's forward is otherwise unchanged.

Each frame is encoded alone (a batch of one), so its features do not depend on which frames share
its batch, and a resumed run (an empty cache) computes the same values as an uninterrupted one.
"""

from __future__ import annotations

import hashlib

import torch
from torch import nn


class FrozenTowerFeatures:
    """Per-frame features of a frozen Qwen2.5-VL vision tower, cached by the frame's patches.

    Args:
        tower: the backbone's vision tower (``model.model.visual``); none of its parameters may
            require a gradient.
        max_mb: the cache's budget; frames beyond it are computed each time (still correct).

    ``__call__(pixel_values (P, D), image_grid_thw (N, 3))`` -> a tuple of N tensors
    (t_i * h_i * w_i / merge**2, H_out): what the tower's ``pooler_output`` holds for each frame,
    split per frame as ``get_image_features`` splits it.
    """

    def __init__(self, tower: nn.Module, max_mb: float = 1024.0) -> None:
        if any(p.requires_grad for p in tower.parameters()):
            raise ValueError("FrozenTowerFeatures needs a frozen tower (a parameter requires a gradient)")
        self.tower = tower
        self.max_bytes = int(max_mb * 2**20)
        self._cache: dict[bytes, torch.Tensor] = {}
        self._bytes = 0
        self.hits = self.misses = 0

    @torch.no_grad()
    def __call__(self, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor) -> tuple[torch.Tensor, ...]:
        sizes = image_grid_thw.prod(-1).tolist()
        if sum(sizes) != pixel_values.shape[0]:
            raise ValueError(f"pixel_values has {pixel_values.shape[0]} patches, image_grid_thw says {sum(sizes)}")
        dtype = next(self.tower.parameters()).dtype
        out = []
        for patches, grid in zip(torch.split(pixel_values, sizes), image_grid_thw):
            key = _frame_key(patches, grid)
            feats = self._cache.get(key)
            if feats is None:
                self.misses += 1
                feats = self.tower(patches.to(dtype), grid_thw=grid[None]).pooler_output
                size = feats.numel() * feats.element_size()
                if self._bytes + size <= self.max_bytes:
                    self._cache[key] = feats
                    self._bytes += size
            else:
                self.hits += 1
            out.append(feats)
        return tuple(out)

    def stats(self) -> dict:
        """Frames cached, cache hits and misses (a miss computes the tower), megabytes held."""
        return {
            "frames": len(self._cache),
            "hits": self.hits,
            "misses": self.misses,
            "mb": round(self._bytes / 2**20, 1),
        }


def _frame_key(patches: torch.Tensor, grid: torch.Tensor) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    h.update(grid.to(torch.int64).numpy().tobytes())
    h.update(str(patches.dtype).encode())
    h.update(patches.detach().contiguous().numpy().tobytes())
    return h.digest()


__all__ = ["FrozenTowerFeatures"]
