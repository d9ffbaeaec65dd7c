"""Config dataclasses of the backbone (``aqf.model``): the tiny Qwen2.5-VL shape, image budget,
sequence construction, generation and optional LoRA."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from aqf.errors import require as _check

# the system turn of every sequence unless a preset sets ``backbone.system_prompt`` (the tiny and
# study presets leave it out: 11 of a sequence's ~53 tokens, the same in every row)
DEFAULT_SYSTEM_PROMPT = "You are a navigation assistant."


@dataclass
class TinyShape:
    """Shape of the in-project Qwen2.5-VL (same HF class as the 3B model, 4.3 M parameters).

    Text: ``hidden_size`` 256, 4 layers, 4 attention heads (head dim 64) with 2 KV heads, MLP 688,
    M-RoPE sections [8, 12, 12] (sum = head_dim / 2) with theta 20 (see ``rope_theta``). Vision: 4
    blocks of width 128 with 4 heads, patch 14, spatial merge 2 (one visual token per 28x28 pixels),
    temporal patch 2, full attention in blocks 1 and 3 (window attention elsewhere), projected to the
    text width.
    """

    hidden_size: int = 256
    num_hidden_layers: int = 4
    num_attention_heads: int = 4
    num_key_value_heads: int = 2
    intermediate_size: int = 688
    mrope_section: tuple[int, int, int] = (8, 12, 12)
    vision_depth: int = 4
    vision_hidden_size: int = 128
    vision_heads: int = 4
    vision_intermediate_size: int = 256
    patch_size: int = 14
    spatial_merge_size: int = 2
    temporal_patch_size: int = 2
    fullatt_block_indexes: tuple[int, ...] = (1, 3)
    vocab_size: int = 1024  # target of the tokenizer trainer (navigation text saturates earlier)
    # M-RoPE gives the width axis the lowest frequencies (sections are consecutive: t, h, w): at the
    # common theta 1e4 the w section rotates by at most 0.003 rad from one visual column to the next
    # (0.15 rad at theta 20), so attention scores hardly see where a token sits. On synthetic two-box
    # frames "where is the red box?" stayed at chance at 1e4 and was learnt by step 500 at theta 20
    # in one run (init-dependent: another initialisation reached 42% by step 1500; README). Text
    # sequences here are short (< 512 tokens).
    rope_theta: float = 20.0

    def __post_init__(self) -> None:
        _check(
            self.hidden_size % self.num_attention_heads == 0,
            f"hidden_size {self.hidden_size} must be divisible by num_attention_heads {self.num_attention_heads}",
        )
        head_dim = self.hidden_size // self.num_attention_heads
        _check(
            sum(self.mrope_section) * 2 == head_dim,
            f"mrope_section {list(self.mrope_section)} must sum to head_dim / 2 = {head_dim // 2}",
        )
        _check(
            self.num_attention_heads % self.num_key_value_heads == 0,
            "num_attention_heads must be a multiple of num_key_value_heads",
        )
        _check(
            all(0 <= i < self.vision_depth for i in self.fullatt_block_indexes),
            f"fullatt_block_indexes {list(self.fullatt_block_indexes)} must lie in [0, vision_depth)",
        )
        _check(self.rope_theta > 1.0, f"rope_theta must be > 1, got {self.rope_theta}")
        _check(self.vocab_size >= 300, f"vocab_size must be >= 300 (bytes + specials), got {self.vocab_size}")


@dataclass
class LoRAConfig:
    enabled: bool = False
    r: int = 16
    alpha: int = 32
    dropout: float = 0.05
    target_modules: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj")


@dataclass
class BackboneConfig:
    """Which backbone to use and how sequences are built.

    ``source``: ``tiny`` (build the in-project model) or a local Qwen2.5-VL directory.
    ``min_pixels`` / ``max_pixels``: the processor's pixel budget (the paper uses max 200,000; the
    tiny preset 140 x 140 = 19,600, i.e. 25 visual tokens). ``hidden_layer``: which hidden-state
    layer feeds parse_pack's instruction side (-1 = last); ``image_latent_layer`` the one whose states
    at the image positions are the image latent (``None``: ``hidden_layer``; an interface reads the
    latent with ``visual_source: image_latent``, direct fusion's default). ``vision_runner``: how
    a batch's frames go through the vision tower when they share one image grid (a camera's frames):
    ``fixed_grid`` as one batch through :class:`~aqf.model.vision_runner.FixedGridVisionEncoder`
    (the same tokens to float rounding, one attention call per block instead of one per window and
    frame), ``tower`` the tower's own forward; ``auto`` is ``fixed_grid`` on a CPU and ``tower`` on a
    GPU (where FlashAttention-2's variable-length kernels serve the tower's own forward).
    """

    source: str = "tiny"
    tiny: TinyShape = field(default_factory=TinyShape)
    min_pixels: int = 56 * 56
    max_pixels: int = 200_000
    dtype: Literal["auto", "float32", "bfloat16"] = "auto"  # auto: bf16 on GPU, fp32 on CPU
    attn_implementation: Literal["auto", "sdpa", "eager", "flash_attention_2"] = "auto"
    hidden_layer: int = -1
    image_latent_layer: int | None = None
    include_boundaries: bool = True  # B_S / E_S positions belong to the instruction side
    vision_runner: Literal["auto", "fixed_grid", "tower"] = "auto"
    bridge: str = ""  # short generation bridge before B_S (not supervised)
    system_prompt: str = DEFAULT_SYSTEM_PROMPT  # "" leaves the system turn out of every sequence
    max_length: int = 512
    max_new_tokens: int = 24
    lora: LoRAConfig = field(default_factory=LoRAConfig)

    def __post_init__(self) -> None:
        _check(
            28 * 28 <= self.min_pixels <= self.max_pixels,
            f"need 784 <= min_pixels <= max_pixels, got {self.min_pixels}, {self.max_pixels}",
        )
        _check(self.max_length >= 32, f"max_length must be >= 32, got {self.max_length}")
        _check(1 <= self.max_new_tokens <= 256, f"max_new_tokens must be in [1, 256], got {self.max_new_tokens}")
