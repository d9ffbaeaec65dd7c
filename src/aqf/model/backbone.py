"""Building, saving and loading the Qwen2.5-VL backbone.

* :func:`build_tiny` — the in-project model: a randomly initialised ``Qwen2_5_VLForConditionalGeneration``
  of :class:`TinyShape` with a tokenizer trained on the project's text; saved as a standard HF
  checkpoint (``config.json``, ``model.safetensors``, tokenizer and image-processor files).
* :func:`qwen_config` with ``shape="qwen2.5-vl-3b"`` — the real 3B shapes, for speed and memory
  benchmarks without a download (random weights).
* :func:`load_backbone` — any local Qwen2.5-VL directory (ours or a downloaded one): checks the
  model type, adds the special tokens the project needs and resizes the embeddings, picks dtype and
  attention implementation for the device, and optionally wraps the language model in PEFT LoRA.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from aqf.errors import AQFError
from aqf.model.configuration_backbone import BackboneConfig, TinyShape
from aqf.model.processor import NavProcessor, build_processor
from aqf.model.tokenizer import (
    IMAGE_PAD,
    VIDEO_PAD,
    VISION_END,
    VISION_START,
    add_special_tokens,
    check_tokenizer,
    token_ids,
    train_tokenizer,
)

# The published Qwen2.5-VL-3B-Instruct shapes (config.json of the release).
QWEN25_VL_3B = {
    "text": dict(
        vocab_size=151936,
        hidden_size=2048,
        intermediate_size=11008,
        num_hidden_layers=36,
        num_attention_heads=16,
        num_key_value_heads=2,
        max_position_embeddings=128000,
        rope_parameters={"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": [16, 24, 24]},
        tie_word_embeddings=True,
    ),
    "vision": dict(
        depth=32,
        hidden_size=1280,
        intermediate_size=3420,
        num_heads=16,
        patch_size=14,
        spatial_merge_size=2,
        temporal_patch_size=2,
        out_hidden_size=2048,
        window_size=112,
        fullatt_block_indexes=[7, 15, 23, 31],
    ),
}
SHAPES = ("tiny", "qwen2.5-vl-3b")


@dataclass
class Backbone:
    model: torch.nn.Module
    processor: NavProcessor
    path: str

    @property
    def tokenizer(self):
        return self.processor.tokenizer

    @property
    def ids(self):
        return token_ids(self.processor.tokenizer)


def qwen_config(tokenizer, shape: str | TinyShape = "tiny"):
    """A ``Qwen2_5_VLConfig`` for ``shape`` whose special ids are the tokenizer's."""
    from transformers import Qwen2_5_VLConfig

    if isinstance(shape, str) and shape not in SHAPES:
        raise AQFError(f"unknown backbone shape '{shape}' (choose from {', '.join(SHAPES)})")
    if shape == "qwen2.5-vl-3b":
        text, vision = dict(QWEN25_VL_3B["text"]), dict(QWEN25_VL_3B["vision"])
        text["vocab_size"] = max(text["vocab_size"], len(tokenizer))
    else:
        t = shape if isinstance(shape, TinyShape) else TinyShape()
        text = dict(
            vocab_size=len(tokenizer),
            hidden_size=t.hidden_size,
            intermediate_size=t.intermediate_size,
            num_hidden_layers=t.num_hidden_layers,
            num_attention_heads=t.num_attention_heads,
            num_key_value_heads=t.num_key_value_heads,
            max_position_embeddings=4096,
            rope_parameters={
                "rope_type": "default",
                "rope_theta": float(t.rope_theta),
                "mrope_section": list(t.mrope_section),
            },
        )
        vision = dict(
            depth=t.vision_depth,
            hidden_size=t.vision_hidden_size,
            intermediate_size=t.vision_intermediate_size,
            num_heads=t.vision_heads,
            patch_size=t.patch_size,
            spatial_merge_size=t.spatial_merge_size,
            temporal_patch_size=t.temporal_patch_size,
            out_hidden_size=t.hidden_size,
            fullatt_block_indexes=list(t.fullatt_block_indexes),
            window_size=112,
        )
    ids = token_ids(tokenizer)
    text.update(bos_token_id=None, eos_token_id=ids.im_end, pad_token_id=ids.pad)
    cfg = Qwen2_5_VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=ids.image,
        video_token_id=tokenizer.convert_tokens_to_ids(VIDEO_PAD),
        vision_start_token_id=ids.vision_start,
        vision_end_token_id=ids.vision_end,
    )
    cfg.tie_word_embeddings = bool(text.get("tie_word_embeddings", False))
    return cfg


def _set_generation_ids(model, tokenizer) -> None:
    ids = token_ids(tokenizer)
    gc = model.generation_config
    gc.eos_token_id, gc.pad_token_id, gc.bos_token_id = ids.im_end, ids.pad, None


def build_tiny(cfg: BackboneConfig, seed: int = 0) -> Backbone:
    """A randomly initialised tiny backbone with a freshly trained tokenizer (deterministic per seed)."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    tok = train_tokenizer(cfg.tiny.vocab_size, seed)
    proc = build_processor(
        tok,
        cfg.min_pixels,
        cfg.max_pixels,
        cfg.tiny.patch_size,
        cfg.tiny.spatial_merge_size,
        cfg.tiny.temporal_patch_size,
    )
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration(qwen_config(tok, cfg.tiny))
    _set_generation_ids(model, tok)
    return Backbone(model.eval(), proc, "tiny")


def build_random(shape: str, tokenizer, device: str = "cpu", dtype: torch.dtype = torch.bfloat16):
    """A randomly initialised model of ``shape`` (e.g. the real 3B shapes) directly on ``device``."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    cfg = qwen_config(tokenizer, shape)
    with torch.device(device):
        model = Qwen2_5_VLForConditionalGeneration(cfg).to(dtype)
    _set_generation_ids(model, tokenizer)
    return model


# the sequence settings a backbone's language model was trained with, kept beside its weights
SEQUENCE_FILE = "aqf_sequence.json"
SEQUENCE_KEYS = ("system_prompt", "bridge")


def save_backbone(bb: Backbone, out: str | Path, sequence: BackboneConfig | None = None) -> Path:
    """Writes model (safetensors), tokenizer and image processor into ``out`` (a standard HF folder).
    ``sequence``: the config whose sequence settings (system turn, bridge) the language model was
    trained with, recorded in ``aqf_sequence.json`` so that a load with other settings is refused."""
    from aqf.io import atomic_write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = bb.model
    if hasattr(model, "merge_and_unload"):  # PEFT: save the merged weights as a plain checkpoint
        model = model.merge_and_unload()
    model.save_pretrained(str(out), safe_serialization=True)
    bb.processor.save_pretrained(str(out))
    if sequence is not None:
        atomic_write_json(out / SEQUENCE_FILE, {k: getattr(sequence, k) for k in SEQUENCE_KEYS})
    return out


def check_sequence_settings(path: str | Path, cfg: BackboneConfig) -> None:
    """Refuses to use a backbone folder with other sequence settings than its language model was
    trained with (its ``aqf_sequence.json``; folders without one are not checked): with another
    system turn every prompt would be one the model never saw, and nothing would say so."""
    from aqf.io import read_json

    f = Path(path) / SEQUENCE_FILE
    if not f.is_file():
        return
    recorded = read_json(f, "the backbone folder is damaged")
    if not isinstance(recorded, dict):
        raise AQFError(f"'{f}' is not a JSON object; the backbone folder is damaged")
    for key in SEQUENCE_KEYS:
        if key in recorded and recorded[key] != getattr(cfg, key):
            raise AQFError(
                f"backbone '{path}' was trained with backbone.{key} = {recorded[key]!r}, but this config has "
                f"{getattr(cfg, key)!r}: its language model would see prompts it was not trained on; pass "
                f"--set 'backbone.{key}={recorded[key]}' (or train a backbone with this config)"
            )


def _device_defaults(cfg: BackboneConfig, device: str) -> tuple[torch.dtype, str]:
    cuda = str(device).startswith("cuda")
    if cfg.dtype == "auto":
        dtype = torch.bfloat16 if cuda else torch.float32
    else:
        dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[cfg.dtype]
    attn = cfg.attn_implementation
    if attn == "auto":
        attn = "sdpa"
        if cuda:
            try:
                import flash_attn  # noqa: F401

                attn = "flash_attention_2"
            except ImportError:
                pass
    return dtype, attn


def check_backbone_dir(path: str | Path) -> dict:
    """The config of a local Qwen2.5-VL checkpoint; anything else is an error that says what to pass."""
    p = Path(path)
    cfg_file = p / "config.json"
    if not p.is_dir():
        raise AQFError(f"backbone '{p}' is not a directory (build one with `aqf backbone build-tiny --out DIR`)")
    try:
        conf = json.loads(cfg_file.read_text())
    except FileNotFoundError:
        raise AQFError(
            f"backbone '{p}' has no config.json; point --backbone at a Qwen2.5-VL checkpoint folder"
        ) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise AQFError(f"backbone config '{cfg_file}' is unreadable ({exc})") from None
    if conf.get("model_type") != "qwen2_5_vl":
        raise AQFError(
            f"backbone '{p}' is a '{conf.get('model_type')}' checkpoint, not Qwen2.5-VL "
            "(model_type qwen2_5_vl); point --backbone at a Qwen2.5-VL folder"
        )
    if not any(p.glob("*.safetensors")) and not any(p.glob("*.bin")):
        raise AQFError(f"backbone '{p}' has no weights (*.safetensors)")
    return conf


def load_backbone(path: str | Path, cfg: BackboneConfig | None = None, device: str = "cpu") -> Backbone:
    """Loads a local Qwen2.5-VL directory for use in this project (see the module docstring).
    A ``cfg`` given is checked against the sequence settings the folder records
    (:func:`check_sequence_settings`); without one only the model is asked for."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    check_backbone_dir(path)
    if cfg is not None:
        check_sequence_settings(path, cfg)
    cfg = cfg or BackboneConfig()
    proc = NavProcessor.from_pretrained(path)
    ip = proc.image_processor
    ip.size = {"shortest_edge": int(cfg.min_pixels), "longest_edge": int(cfg.max_pixels)}
    tok = proc.tokenizer
    added = add_special_tokens(tok)
    if tok.chat_template is None:
        from aqf.model.tokenizer import CHAT_TEMPLATE

        tok.chat_template = CHAT_TEMPLATE
    check_tokenizer(tok)
    dtype, attn = _device_defaults(cfg, device)
    try:
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(str(path), dtype=dtype, attn_implementation=attn)
    except Exception as exc:  # a truncated model.safetensors raises safetensors' own error type
        if "safetensor" not in type(exc).__name__.lower() and not isinstance(exc, (OSError, EOFError)):
            raise
        raise AQFError(
            f"backbone '{path}': its weights cannot be read ({type(exc).__name__}: {str(exc)[:200]}); "
            "the file is corrupt or truncated"
        ) from None
    for name, want in (
        ("image_token_id", IMAGE_PAD),
        ("vision_start_token_id", VISION_START),
        ("vision_end_token_id", VISION_END),
    ):
        if getattr(model.config, name) != tok.convert_tokens_to_ids(want):
            raise AQFError(
                f"backbone '{path}': config.{name} = {getattr(model.config, name)} but the tokenizer "
                f"has {want} = {tok.convert_tokens_to_ids(want)}; tokenizer and model do not belong together"
            )
    if added or model.get_input_embeddings().weight.shape[0] < len(tok):
        model.resize_token_embeddings(len(tok))
    _set_generation_ids(model, tok)
    model.to(device)
    if cfg.lora.enabled:
        model = apply_lora(model, cfg)
    return Backbone(model.eval(), proc, str(path))


def apply_lora(model, cfg: BackboneConfig):
    """Wraps the language model's attention projections in LoRA adapters (vision tower untouched)."""
    try:
        from peft import LoraConfig, get_peft_model
    except ImportError:
        raise AQFError("backbone.lora.enabled needs the 'peft' package (pip install peft)") from None
    lc = cfg.lora
    # only the language model's modules: the vision blocks use qkv/proj names, not q_proj/...
    targets = rf"^(?!.*visual).*\.({'|'.join(lc.target_modules)})$"
    return get_peft_model(
        model, LoraConfig(r=lc.r, lora_alpha=lc.alpha, lora_dropout=lc.dropout, target_modules=targets)
    )


def backbone_from_config(cfg: BackboneConfig, seed: int = 0, device: str = "cpu") -> Backbone:
    """``cfg.source == "tiny"`` builds the tiny model; anything else is a local directory to load."""
    if cfg.source == "tiny":
        bb = build_tiny(cfg, seed)
        bb.model.to(device)
        if cfg.lora.enabled:
            bb.model = apply_lora(bb.model, cfg)
        return bb
    return load_backbone(cfg.source, cfg, device)
