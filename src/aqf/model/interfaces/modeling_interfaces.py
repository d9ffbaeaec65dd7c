"""The two action-facing interfaces (paper §3.2-3.3). Each maps a parse_pack to ``z``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from aqf.errors import AQFError
from aqf.model.interfaces.configuration_interfaces import ActionQFormerConfig, DirectFusionConfig
from aqf.model.interfaces.layers import AttentionBlock, FeedForward, ImagePositionEncoding, masked_mean
from aqf.model.parse_pack import ParsePack


@dataclass
class InterfaceOutput:
    """``z`` (B, d_model) conditions the policy head. ``instruction_repr`` / ``image_repr`` (B, d_model)
    are the masked means of the projected instruction and image tokens (the analysis' "Instr Repr"
    and "Img Repr" levels); ``tokens`` (B, N, d_model) the fused tokens (direct fusion) or the final
    query states (Action QFormer); ``cross_attention`` (B, K, M, N_I) the queries' head-averaged
    attention over the image tokens per layer, when asked for."""

    z: torch.Tensor
    instruction_repr: torch.Tensor
    image_repr: torch.Tensor
    tokens: torch.Tensor
    cross_attention: torch.Tensor | None = None


class InputProjection(nn.Module):
    """LayerNorm + linear from a backbone width to the interface width (the vision tower's merged
    output is not normalised, the LM's last hidden state is)."""

    def __init__(self, d_in: int, d_model: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_in)
        self.proj = nn.Linear(d_in, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.norm(x))


class ImageInput(InputProjection):
    """The image side of an interface: the :class:`InputProjection` of the chosen visual source
    (same parameters, so checkpoints without a position encoding load unchanged), plus the tokens'
    grid position when ``cfg.image_position`` asks for it (the pack must then carry ``image_grid``)."""

    def __init__(self, cfg, d_image: int) -> None:
        super().__init__(d_image, cfg.d_model)
        self.source = cfg.visual_source
        self.position = (
            ImagePositionEncoding(cfg.d_model, cfg.image_position_frequencies)
            if cfg.image_position == "sincos_2d"
            else None
        )

    def forward(self, pack: ParsePack) -> torch.Tensor:
        """(B, N_I, d_model) projected image tokens of ``pack``."""
        x = super().forward(pack.image(self.source))
        if self.position is None:
            return x
        if pack.image_grid is None:
            raise AQFError(
                "this interface encodes the image tokens' positions (image_position: sincos_2d) but the "
                "parse_pack carries no image_grid; build it with build_parse_pack(..., image_grid=...)"
            )
        return x + self.position(pack.image_grid, x.shape[1]).to(x.dtype)


class DirectFusion(nn.Module):
    """``z = Pool(SelfAttn(Concat(H_I, H_S)))`` (paper §3.2).

    Args:
        d_image: width of the chosen visual source's tokens; d_text: the LM hidden width.
    """

    def __init__(self, cfg: DirectFusionConfig, d_image: int, d_text: int) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.image_in = ImageInput(cfg, d_image)
        self.instruction_in = InputProjection(d_text, d)
        self.type_embedding = nn.Parameter(torch.zeros(2, d))  # 0: image token, 1: instruction token
        nn.init.normal_(self.type_embedding, std=0.02)
        self.attn = nn.ModuleList(
            AttentionBlock(d, cfg.num_heads, cfg.dropout, cross=False) for _ in range(cfg.num_layers)
        )
        self.ffn = nn.ModuleList(FeedForward(d, cfg.ffn_mult, cfg.dropout) for _ in range(cfg.num_layers))
        self.out_norm = nn.LayerNorm(d)

    def forward(self, pack: ParsePack, need_weights: bool = False) -> InterfaceOutput:
        img = self.image_in(pack) + self.type_embedding[0]
        ins = self.instruction_in(pack.instruction) + self.type_embedding[1]
        x = torch.cat([img, ins], 1)  # (B, N_I + N_S, d)
        mask = torch.cat([pack.image_mask, pack.instruction_mask], 1)
        for attn, ffn in zip(self.attn, self.ffn):
            x, _ = attn(x, kv_mask=mask)
            x = ffn(x)
        x = self.out_norm(x)
        z = masked_mean(x, mask) if self.cfg.pool == "mean" else x[:, 0]
        return InterfaceOutput(z, masked_mean(ins, pack.instruction_mask), masked_mean(img, pack.image_mask), x)


class QFormerLayer(nn.Module):
    """One Action QFormer layer: queries absorb the instruction, then read the image.

    ``Q~ = [SelfAttn(Concat(Q, H_S))]_query`` (+ FFN), then ``Q' = CrossAttn(Q~, H_I)`` (+ FFN)."""

    def __init__(self, d: int, num_heads: int, ffn_mult: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = AttentionBlock(d, num_heads, dropout, cross=False)
        self.self_ffn = FeedForward(d, ffn_mult, dropout)
        self.cross_attn = AttentionBlock(d, num_heads, dropout, cross=True)
        self.cross_ffn = FeedForward(d, ffn_mult, dropout)

    def forward(
        self,
        q: torch.Tensor,
        instruction: torch.Tensor,
        instruction_mask: torch.Tensor,
        image: torch.Tensor,
        image_mask: torch.Tensor,
        need_weights: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        M = q.shape[1]
        x = torch.cat([q, instruction], 1)
        mask = torch.cat([torch.ones(q.shape[:2], dtype=torch.bool, device=q.device), instruction_mask], 1)
        x, _ = self.self_attn(x, kv_mask=mask)
        q = self.self_ffn(x[:, :M])  # keep the query slice; H_S is not carried forward
        q, w = self.cross_attn(q, image, kv_mask=image_mask, need_weights=need_weights)
        return self.cross_ffn(q), w


class ActionQFormer(nn.Module):
    """``z = AQF(Q^0, H_S, H_I)`` (paper §3.3): M learnable queries through K :class:`QFormerLayer`;
    the pooled final queries combined with the pooled instruction tokens (queries alone with
    ``query_only``)."""

    def __init__(self, cfg: ActionQFormerConfig, d_image: int, d_text: int) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.queries = nn.Parameter(torch.randn(cfg.num_queries, d) * 0.02)  # Q^0
        self.image_in = ImageInput(cfg, d_image)
        self.instruction_in = InputProjection(d_text, d)
        self.layers = nn.ModuleList(
            QFormerLayer(d, cfg.num_heads, cfg.ffn_mult, cfg.dropout) for _ in range(cfg.num_layers)
        )
        self.query_norm = nn.LayerNorm(d)
        self.readout = nn.Linear(d if cfg.query_only else 2 * d, d)

    def encode_queries(
        self, pack: ParsePack, need_weights: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Final query states Q^K (B, M, d), projected instruction (B, N_S, d) and image (B, N_I, d)
        tokens, and the per-layer cross-attention (B, K, M, N_I) when ``need_weights``."""
        img = self.image_in(pack)
        ins = self.instruction_in(pack.instruction)
        q = self.queries.unsqueeze(0).expand(img.shape[0], -1, -1)
        maps = []
        for layer in self.layers:
            q, w = layer(q, ins, pack.instruction_mask, img, pack.image_mask, need_weights)
            maps.append(w)
        return self.query_norm(q), ins, img, (torch.stack(maps, 1) if need_weights else None)

    def combine(self, queries: torch.Tensor, instruction_repr: torch.Tensor) -> torch.Tensor:
        """``z`` from the final queries (B, M, d) and the pooled instruction (B, d)."""
        pooled = queries.mean(1)
        if self.cfg.query_only:
            return self.readout(pooled)
        return self.readout(torch.cat([pooled, instruction_repr], -1))

    def forward(self, pack: ParsePack, need_weights: bool = False) -> InterfaceOutput:
        q, ins, img, maps = self.encode_queries(pack, need_weights)
        ins_repr = masked_mean(ins, pack.instruction_mask)
        return InterfaceOutput(self.combine(q, ins_repr), ins_repr, masked_mean(img, pack.image_mask), q, maps)
