"""The Qwen2.5-VL vision tower for one image size, as a graph ``torch.compile`` can capture whole.

``Qwen2_5_VisionTransformerPretrainedModel.forward`` rebuilds, at every call, the rotary positions,
the window order and the window boundaries of the image grid (Python loops and ``.tolist()``), and
its non-flash attention splits every windowed block into one attention call per window, sized by
``.tolist()`` of those boundaries. For a robot's camera the grid never changes, so
:class:`FixedGridVisionEncoder` computes all of that once, at construction, with the tower's own
functions, and runs each block's attention as one call with a block-diagonal mask over the
windows. The weights are the tower's own modules (nothing is copied, so a loaded or trained tower
is what runs); the output is the tower's ``pooler_output`` for that grid, to float rounding
(tested). With no data-dependent operation left, ``torch.compile`` captures it as one graph (the
tower's own forward breaks into six).

Training batches hold many frames of the same camera: the encoder takes any number of images of
its grid at once, as one (images, S, D) batch through every block (one attention call per block
for the whole batch, where the tower's own forward makes one per window and image).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

__all__ = ["FixedGridVisionEncoder", "SharedGridTower", "encoder_outputs", "vision_tower"]


def vision_tower(model: torch.nn.Module) -> torch.nn.Module | None:
    """The vision tower (``visual``) of a Qwen2.5-VL model, also under a PEFT (LoRA) wrapper; None
    for a model without one."""
    for name, m in model.named_modules():
        if name.endswith("visual") and not name.endswith(".visual.visual"):
            return m
    return None


def _segment_mask(cu_seqlens: torch.Tensor, seq_len: int) -> torch.Tensor:
    """(S, S) True where two positions lie in the same segment [cu[s], cu[s + 1]): the packed
    variable-length attention of ``cu_seqlens`` as one block-diagonal mask."""
    segment = torch.bucketize(torch.arange(seq_len, device=cu_seqlens.device), cu_seqlens[1:], right=True)
    return segment[:, None] == segment[None, :]


class FixedGridVisionEncoder(torch.nn.Module):
    """``visual``: a Qwen2.5-VL vision tower (``model.model.visual``); ``grid_thw``: (1, 3) the
    (temporal, height, width) patch grid of the images it will see (the processor's
    ``image_grid_thw`` for one frame).

    ``forward(pixel_values)``: pixel values (N * t * h * w, C * temporal * patch^2) of N images of
    that grid, image after image -> merged visual tokens (N * t * h * w / merge^2, out_hidden_size),
    in the order of ``visual(pixel_values, grid_thw=grid_thw.repeat(N, 1)).pooler_output``."""

    def __init__(self, visual: torch.nn.Module, grid_thw: torch.Tensor) -> None:
        super().__init__()
        from transformers.vision_utils import get_vision_cu_seqlens, get_vision_position_ids, get_vision_window_index

        grid = torch.as_tensor(grid_thw, dtype=torch.long).reshape(-1, 3)
        if grid.shape[0] != 1:
            raise ValueError(f"FixedGridVisionEncoder takes the grid of one image, got {grid.shape[0]} rows")
        self.visual = visual
        self.grid = tuple(int(v) for v in grid[0])
        unit = int(visual.spatial_merge_unit)
        seq_len = self.grid[0] * self.grid[1] * self.grid[2]
        device = next(visual.parameters()).device
        grid = grid.to(device)
        with torch.no_grad():
            position_ids = get_vision_position_ids(grid, visual.spatial_merge_size)
            window_index, cu_window = get_vision_window_index(
                grid,
                spatial_merge_size=visual.spatial_merge_size,
                window_size=visual.window_size,
                patch_size=visual.patch_size,
            )
            window_index = window_index.to(device)
            cos, sin = visual.rotary_emb(torch.empty(seq_len, 1, device=device), position_ids)
            cos = visual.permute_input_for_window_attn(cos, window_index, seq_len=seq_len)
            sin = visual.permute_input_for_window_attn(sin, window_index, seq_len=seq_len)
            window_mask = _segment_mask(cu_window.to(device), seq_len)
            # the full-attention blocks attend within each temporal slice (one slice: everywhere)
            slices = get_vision_cu_seqlens(grid)
            full_mask = _segment_mask(slices.to(device), seq_len) if len(slices) > 2 else None
        self.seq_len, self.unit = seq_len, unit
        self.register_buffer("cos", cos, persistent=False)
        self.register_buffer("sin", sin, persistent=False)
        self.register_buffer("window_index", window_index, persistent=False)
        self.register_buffer("reverse_index", torch.argsort(window_index), persistent=False)
        self.register_buffer("window_mask", window_mask, persistent=False)
        self.register_buffer("full_mask", full_mask, persistent=False)
        self.full_attention = frozenset(int(i) for i in visual.fullatt_block_indexes)

    def _attention(self, attn, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """``Qwen2_5_VLVisionAttention`` over (N, S, D) with one masked attention call."""
        from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import apply_rotary_pos_emb_vision

        N, S = x.shape[:2]
        q, k, v = attn.qkv(x).reshape(N, S, 3, attn.num_heads, -1).permute(2, 0, 1, 3, 4).unbind(0)
        q, k = apply_rotary_pos_emb_vision(q, k, self.cos, self.sin)  # (N, S, heads, head_dim)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (N, heads, S, head_dim)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=attn.scaling)
        return attn.proj(out.transpose(1, 2).reshape(N, S, -1))

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        vis = self.visual
        if pixel_values.ndim != 2 or pixel_values.shape[0] % self.seq_len:
            raise ValueError(
                f"pixel values {tuple(pixel_values.shape)} are not whole images of {self.seq_len} patches "
                f"(grid {self.grid})"
            )
        n = pixel_values.shape[0] // self.seq_len
        # the patch embedding is a Conv3d whose kernel equals its stride: one matrix multiply of each
        # patch's row with the flattened kernel (the row is laid out as (C, temporal, P, P), as the
        # convolution's view of it)
        weight = vis.patch_embed.proj.weight
        h = F.linear(pixel_values.to(weight.dtype), weight.reshape(weight.shape[0], -1))
        h = h.reshape(n, self.seq_len // self.unit, self.unit, -1)[:, self.window_index].reshape(n, self.seq_len, -1)
        for i, blk in enumerate(vis.blocks):
            mask = self.full_mask if i in self.full_attention else self.window_mask
            h = h + self._attention(blk.attn, blk.norm1(h), mask)
            h = h + blk.mlp(blk.norm2(h))
        merged = vis.merger(h.reshape(n * self.seq_len, -1)).reshape(n, self.seq_len // self.unit, -1)
        return merged[:, self.reverse_index].reshape(n * (self.seq_len // self.unit), -1)


def encoder_outputs(tokens: torch.Tensor, image_grid_thw: torch.Tensor, merge_size: int) -> dict:
    """The backbone's ``mm_encoder_outputs`` for merged visual tokens (N, D) computed outside its
    own tower forward, split per image as its ``get_image_features`` splits them (the rows of
    ``image_grid_thw`` (B, 3)); passed in place of ``pixel_values``."""
    from transformers.modeling_outputs import BaseModelOutputWithPooling

    per_image = (image_grid_thw.prod(-1) // merge_size**2).tolist()
    return {"image": BaseModelOutputWithPooling(pooler_output=tuple(torch.split(tokens, per_image)))}


class SharedGridTower:
    """:class:`FixedGridVisionEncoder` s of one tower for batches of frames that share one image grid
    (a camera's frames; every training batch of the simulator's data), built at the first batch of
    a grid and kept per (grid, device, dtype). Not a module: it holds the tower, whose parameters
    stay the backbone's."""

    def __init__(self, visual: torch.nn.Module) -> None:
        self.visual = visual
        self._encoders: dict[tuple, FixedGridVisionEncoder] = {}
        # applied to each encoder when it is built (e.g. compiling it in place for training)
        self.prepare: Callable[[FixedGridVisionEncoder], None] | None = None

    def encoder_for(self, image_grid_thw: torch.Tensor) -> FixedGridVisionEncoder | None:
        """The encoder for a batch with ``image_grid_thw`` (B, 3), or None when its rows differ
        (the tower's own forward then runs). It maps the batch's ``pixel_values`` to its merged
        tokens (sum of the frames' tokens, out_hidden_size)."""
        grid = image_grid_thw.reshape(-1, 3)
        if not bool((grid == grid[:1]).all()):
            return None
        weight = self.visual.patch_embed.proj.weight
        key = (tuple(int(v) for v in grid[0]), weight.device, weight.dtype)
        if key not in self._encoders:
            encoder = FixedGridVisionEncoder(self.visual, grid[:1])
            if self.prepare is not None:
                self.prepare(encoder)
            self._encoders[key] = encoder
        return self._encoders[key]

    def encoders(self) -> list[FixedGridVisionEncoder]:
        """The encoders built so far (one per grid, device and dtype seen)."""
        return list(self._encoders.values())
