"""``parse_pack``: the backbone's hidden states split into the parts the action interfaces read
(paper Supplement A.4), located only from boundary-token positions.

* image side, vision source: the vision encoder's merged output for the image, before the language
  model (the default visual source of both interfaces);
* image side, latent source: the language model's hidden states at the image positions (between
  B_I = ``<|vision_start|>`` and E_I = ``<|vision_end|>``);
* instruction side: hidden states from B_S to E_S (inclusive by default; exclusive with
  ``include_boundaries=False``). Without an E_S (a generation that hit its token cap) the span runs
  to the last real token and ``has_end`` is False; without a B_S it covers the generated tokens.

Rows are padded to the batch's longest part; the masks say which entries are real. Detach flags
cut the gradient into a component (gradient routing builds on them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from aqf.errors import AQFError
from aqf.model.tokenizer import TokenIds


@dataclass(frozen=True)
class DetachFlags:
    image: bool = False  # vision-encoder image tokens
    image_latent: bool = False  # LM hidden states at the image positions
    instruction: bool = False  # instruction-side hidden states


@dataclass
class ParsePack:
    """Shapes: ``image_tokens`` / ``image_latent`` (B, N_I, D), ``image_mask`` (B, N_I) bool,
    ``instruction`` (B, N_S, D), ``instruction_mask`` (B, N_S) bool, ``has_start`` / ``has_end`` (B,).
    ``image_grid`` (B, 2) long, when known: the rows and columns of each image's merged token grid
    (its tokens come in row-major order), which an interface with an image position encoding reads."""

    image_tokens: torch.Tensor
    image_latent: torch.Tensor
    image_mask: torch.Tensor
    instruction: torch.Tensor
    instruction_mask: torch.Tensor
    has_start: torch.Tensor
    has_end: torch.Tensor
    image_positions: list[torch.Tensor] = field(default_factory=list)
    instruction_positions: list[torch.Tensor] = field(default_factory=list)
    detached: DetachFlags = field(default_factory=DetachFlags)
    image_grid: torch.Tensor | None = None

    def image(self, source: str = "vision_encoder") -> torch.Tensor:
        if source == "vision_encoder":
            return self.image_tokens
        if source == "image_latent":
            return self.image_latent
        raise AQFError(f"unknown visual source '{source}' (choose from vision_encoder, image_latent)")


def pad_parts(parts: list[torch.Tensor], dim: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(len(parts), N, dim) zero-padded copies of the (n_i, dim) ``parts`` with their (len(parts), N)
    bool mask, N = the longest part (at least 1); dtype and device of ``like``."""
    n = max([len(p) for p in parts] + [1])
    out = like.new_zeros((len(parts), n, dim))
    mask = torch.zeros((len(parts), n), dtype=torch.bool, device=like.device)
    for i, p in enumerate(parts):
        out[i, : len(p)] = p
        mask[i, : len(p)] = True
    return out, mask


def merged_image_grid(image_grid_thw: torch.Tensor, merge_size: int) -> torch.Tensor:
    """(B, 2) rows and columns of the merged visual-token grid of each frame, from the processor's
    ``image_grid_thw`` (B, 3) patch grid and the vision tower's ``spatial_merge_size``."""
    thw = torch.as_tensor(image_grid_thw, dtype=torch.long).reshape(-1, 3)
    if (thw[:, 0] != 1).any():
        raise AQFError(f"one frame per image expected, got temporal grid sizes {thw[:, 0].tolist()}")
    if ((thw[:, 1:] % merge_size) != 0).any():
        raise AQFError(f"patch grids {thw[:, 1:].tolist()} are not divisible by the merge size {merge_size}")
    return thw[:, 1:] // merge_size


def span_positions(
    row: torch.Tensor,
    ids: TokenIds,
    valid: torch.Tensor | None = None,
    include_boundaries: bool = True,
    generated_from: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, bool, bool]:
    """Image and instruction positions of one sequence (1-D ids), from the boundary tokens only."""
    dev = row.device
    last = int(valid.nonzero().max()) if valid is not None and valid.any() else len(row) - 1
    vs = (row == ids.vision_start).nonzero().flatten()
    ve = (row == ids.vision_end).nonzero().flatten()
    if len(vs) != 1 or len(ve) != 1 or int(ve[0]) <= int(vs[0]):
        raise AQFError(
            f"a sequence must hold exactly one image between <|vision_start|> and <|vision_end|> "
            f"(found {len(vs)} starts and {len(ve)} ends)"
        )
    img = torch.arange(int(vs[0]) + 1, int(ve[0]), device=dev)
    bs = (row == ids.instr_start).nonzero().flatten()
    bs = bs[bs > int(ve[0])]
    has_start = len(bs) > 0
    if has_start:
        start = int(bs[-1])
    else:
        start = generated_from if generated_from is not None else last + 1
    es = (row == ids.instr_end).nonzero().flatten()
    es = es[es > start]
    has_end = len(es) > 0
    end = int(es[0]) if has_end else last
    lo = start if (include_boundaries or not has_start) else start + 1
    hi = end if (include_boundaries or not has_end) else end - 1
    instr = torch.arange(lo, hi + 1, device=dev) if hi >= lo else torch.zeros(0, dtype=torch.long, device=dev)
    return img, instr, has_start, has_end


def build_parse_pack(
    input_ids: torch.Tensor,
    hidden: torch.Tensor,
    image_features,
    ids: TokenIds,
    attention_mask: torch.Tensor | None = None,
    include_boundaries: bool = True,
    detach: DetachFlags = DetachFlags(),
    generated_from: int | None = None,
    image_grid: torch.Tensor | None = None,
    image_hidden: torch.Tensor | None = None,
) -> ParsePack:
    """Builds the pack of a batch.

    Args:
        input_ids: (B, T) token ids (left or right padded).
        hidden: (B, T, D) hidden states of the chosen layer at every position.
        image_features: the vision encoder's output, one (N_I, D) tensor per image (one image per row),
            or one (sum N_I, D) tensor split by the image-token counts.
        attention_mask: (B, T), 1 on real tokens.
        generated_from: index of the first generated position (used when a generation has no B_S).
        image_grid: (B, 2) rows and columns of each image's merged token grid
            (:func:`merged_image_grid`), kept in the pack for position-aware interfaces.
        image_hidden: (B, T', D) hidden states of another layer whose rows at the image positions
            are the image latent (``backbone.image_latent_layer``; T' covers the prompt, e.g. a
            generation's prefill); None takes the latent from ``hidden``.
    """
    B = input_ids.shape[0]
    if isinstance(image_features, torch.Tensor):
        counts = [int((r == ids.image).sum()) for r in input_ids]
        image_features = list(torch.split(image_features, counts, dim=0))
    if len(image_features) != B:
        raise AQFError(f"{len(image_features)} images for {B} sequences (one image per sequence)")
    if image_grid is not None:
        image_grid = torch.as_tensor(image_grid, dtype=torch.long, device=hidden.device).reshape(-1, 2)
        if len(image_grid) != B:
            raise AQFError(f"{len(image_grid)} image grids for {B} sequences")
        for b, (rows, cols) in enumerate(image_grid.tolist()):
            if rows * cols != len(image_features[b]):
                raise AQFError(
                    f"image {b} has {len(image_features[b])} visual tokens but a {rows} x {cols} merged grid"
                )
    img_pos, ins_pos, starts, ends, vis, lat, ins = [], [], [], [], [], [], []
    for b in range(B):
        valid = attention_mask[b].bool() if attention_mask is not None else None
        ip, sp, hs, he = span_positions(input_ids[b], ids, valid, include_boundaries, generated_from)
        if len(ip) != len(image_features[b]):
            raise AQFError(
                f"sequence {b} has {len(ip)} image positions but its image has {len(image_features[b])} visual tokens"
            )
        img_pos.append(ip)
        ins_pos.append(sp)
        starts.append(hs)
        ends.append(he)
        vis.append(image_features[b])
        lat.append((hidden if image_hidden is None else image_hidden)[b, ip])
        ins.append(hidden[b, sp])
    D = hidden.shape[-1]
    image_tokens, image_mask = pad_parts(vis, image_features[0].shape[-1], hidden)
    image_latent, _ = pad_parts(lat, D, hidden)
    instruction, instruction_mask = pad_parts(ins, D, hidden)
    if detach.image:
        image_tokens = image_tokens.detach()
    if detach.image_latent:
        image_latent = image_latent.detach()
    if detach.instruction:
        instruction = instruction.detach()
    dev = hidden.device
    return ParsePack(
        image_tokens,
        image_latent,
        image_mask,
        instruction,
        instruction_mask,
        torch.tensor(starts, device=dev),
        torch.tensor(ends, device=dev),
        img_pos,
        ins_pos,
        detach,
        image_grid,
    )
