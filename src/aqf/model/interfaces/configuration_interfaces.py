"""Config dataclasses of the two action-facing interfaces (paper §3.2-3.3, Supplement A.6).

Both read the same :class:`~aqf.model.parse_pack.ParsePack` and produce an action-facing
representation ``z`` of width ``d_model``. The Action QFormer's ablations of the paper are plain
values here (``ABLATIONS`` names them as config overrides):

* ``visual_source``: ``vision_encoder`` (the Action QFormer's default: the vision tower's merged
  output) or ``image_latent`` (direct fusion's default, the methodology's H_I: the language model's
  hidden states at the image positions, layer ``backbone.image_latent_layer``);
* ``query_only``: ``z`` from the pooled queries alone, without the instruction representation;
* reduced depth (``num_layers``) and reduced queries (``num_queries``).

``image_position`` (both interfaces) says whether the image tokens carry their place in the
frame: ``none`` (the paper's equations read the tokens as the backbone gives them) or ``sincos_2d``
(a learned map of 2-D sine-cosine features of each token's grid position added to the projected
tokens; :class:`~aqf.model.interfaces.layers.ImagePositionEncoding`).
"""

from __future__ import annotations

from dataclasses import dataclass

from aqf.errors import require as _check

VISUAL_SOURCES: tuple[str, ...] = ("vision_encoder", "image_latent")
POOLINGS: tuple[str, ...] = ("mean", "first")
IMAGE_POSITIONS: tuple[str, ...] = ("none", "sincos_2d")


@dataclass
class AttentionStackConfig:
    """What both interfaces share: width, depth, heads, FFN width multiple, dropout, visual source,
    the image tokens' position encoding."""

    d_model: int = 256
    num_layers: int = 2
    num_heads: int = 4
    ffn_mult: int = 4
    dropout: float = 0.0
    visual_source: str = "vision_encoder"
    image_position: str = "none"
    image_position_frequencies: int = 4

    def _check_stack(self, prefix: str) -> None:
        _check(self.num_heads >= 1, f"{prefix}.num_heads must be >= 1, got {self.num_heads}")
        _check(
            self.d_model >= 8 and self.d_model % self.num_heads == 0,
            f"{prefix}.d_model ({self.d_model}) must be >= 8 and divisible by num_heads ({self.num_heads})",
        )
        _check(self.num_layers >= 1, f"{prefix}.num_layers must be >= 1, got {self.num_layers}")
        _check(self.ffn_mult >= 1, f"{prefix}.ffn_mult must be >= 1, got {self.ffn_mult}")
        _check(0.0 <= self.dropout < 1.0, f"{prefix}.dropout must be in [0, 1), got {self.dropout}")
        _check(
            self.visual_source in VISUAL_SOURCES,
            f"unknown {prefix}.visual_source '{self.visual_source}' (choose from {', '.join(VISUAL_SOURCES)})",
        )
        _check(
            self.image_position in IMAGE_POSITIONS,
            f"unknown {prefix}.image_position '{self.image_position}' (choose from {', '.join(IMAGE_POSITIONS)})",
        )
        _check(
            1 <= self.image_position_frequencies <= 16,
            f"{prefix}.image_position_frequencies must be in [1, 16], got {self.image_position_frequencies}",
        )


@dataclass
class DirectFusionConfig(AttentionStackConfig):
    """``SelfAttn(Concat(H_I, H_S)) -> Pool -> z``: ``num_layers`` pre-norm transformer layers over
    the concatenated image and instruction tokens (each projected to ``d_model`` and tagged with a
    learned type embedding), then masked mean pooling (``pool = mean``) or the first image token."""

    pool: str = "mean"
    # the methodology's H_I: the backbone's hidden states at the image positions (paper §3.2), so
    # the image side's action gradient passes through the language model (the Action QFormer's
    # default is the vision encoder's output, the paper's "Embedding vs Latent" ablation)
    visual_source: str = "image_latent"

    def __post_init__(self) -> None:
        self._check_stack("policy.direct_fusion")
        _check(
            self.pool in POOLINGS,
            f"unknown policy.direct_fusion.pool '{self.pool}' (choose from {', '.join(POOLINGS)})",
        )


@dataclass
class ActionQFormerConfig(AttentionStackConfig):
    """M learnable queries, K layers; per layer: self-attention over ``[Q; H_S]`` keeping the query
    slice, then cross-attention from the queries to ``H_I``, each as a pre-norm residual block
    followed by a residual FFN. ``z = W [mean(Q_K); mean(H_S)]`` (``W mean(Q_K)`` with ``query_only``)."""

    num_layers: int = 4
    num_queries: int = 16
    query_only: bool = False

    def __post_init__(self) -> None:
        self._check_stack("policy.action_qformer")
        _check(self.num_queries >= 1, f"policy.action_qformer.num_queries must be >= 1, got {self.num_queries}")


# The paper's Action QFormer ablations (Supplement B.3) as config overrides. The reduced variants
# halve depth (4 -> 2 layers) and queries (16 -> 8); the paper does not give its reduced sizes.
ABLATIONS: dict[str, tuple[str, ...]] = {
    "image_latent": ("policy.interface=action_qformer", "policy.action_qformer.visual_source=image_latent"),
    "query_only": ("policy.interface=action_qformer", "policy.action_qformer.query_only=true"),
    "reduced_depth": ("policy.interface=action_qformer", "policy.action_qformer.num_layers=2"),
    "reduced_queries": ("policy.interface=action_qformer", "policy.action_qformer.num_queries=8"),
}
