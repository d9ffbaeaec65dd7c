"""What the analyses read from one policy on a fixed set of inputs: the four representation levels,
the instruction-span hidden states with their token groups, and instruction-to-visual attention.

Token groups are defined here and only here:

* ``boundary``: the instruction boundary tokens B_S / E_S;
* ``control``: words of the motion vocabulary (``CONTROL_WORDS``: move, turn, veer, stop, ...);
* ``spatial``: direction and relation words (``SPATIAL_WORDS``: left, right, ahead, around, ...);
* ``other``: everything else (articles, object nouns, colours).

Attention comes from one teacher-forced forward with the ``eager`` attention implementation (the
only one that returns weights); :func:`extract` checks that its hidden states agree with the
model's default implementation to within ``EAGER_TOLERANCE``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from aqf.data.grammar import OBJECT_NOUNS, parse
from aqf.errors import AQFError

TOKEN_GROUPS = ("boundary", "control", "spatial", "other")
CONTROL_WORDS = frozenset(
    {
        "move",
        "go",
        "turn",
        "veer",
        "arc",
        "make",
        "stop",
        "follow",
        "head",
        "pass",
        "forward",
        "straight",
        "sharp",
        "slightly",
    }
)
SPATIAL_WORDS = frozenset({"left", "right", "ahead", "around", "towards", "toward", "through", "front", "back"})
EAGER_TOLERANCE = 1e-3
BACKBONE_INPUTS = ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids")


def token_group(token: str, boundary: bool = False) -> str:
    """The group of one decoded token (whitespace and case ignored)."""
    if boundary:
        return "boundary"
    w = token.strip().lower()
    if w in CONTROL_WORDS:
        return "control"
    if w in SPATIAL_WORDS:
        return "spatial"
    return "other"


def phrase_span(words: list[str], instruction: str) -> list[int]:
    """Indices (into ``words``, the decoded instruction tokens) of the target noun of an object
    template ("move towards the chair" -> the token "chair"); empty when there is none."""
    instr = parse(instruction)
    if instr is None or instr.target is None:
        return []
    cat = instr.target.category
    nouns = OBJECT_NOUNS.get(cat, (instr.target.noun,)) if cat else (instr.target.noun,)
    clean = [w.strip().lower() for w in words]
    for noun in sorted(nouns, key=len, reverse=True):
        parts = noun.split()
        for i in range(len(clean) - len(parts) + 1):
            if clean[i : i + len(parts)] == parts:
                return list(range(i, i + len(parts)))
    return []


@dataclass
class Features:
    """Per row: ``action`` (B, H*4) the medoid trajectory, ``action_repr`` / ``instr_repr`` /
    ``img_repr`` (B, d_model); ``tokens[b]`` (N_S, D) instruction-span hidden states with
    ``words[b]`` and ``groups[b]``; ``attention[b]`` (layers, heads, N_I) attention of the row's
    phrase tokens over the image tokens (None without a phrase); ``grid[b]`` the image-token grid."""

    action: np.ndarray
    action_repr: np.ndarray
    instr_repr: np.ndarray
    img_repr: np.ndarray
    tokens: list[np.ndarray]
    words: list[list[str]]
    groups: list[list[str]]
    attention: list[np.ndarray | None] = field(default_factory=list)
    grid: list[tuple[int, int]] = field(default_factory=list)
    eager_max_abs_diff: float = 0.0


def _grid(thw: torch.Tensor, merge: int) -> tuple[int, int]:
    return int(thw[1]) // merge, int(thw[2]) // merge


@torch.no_grad()
def extract(
    model,
    rows: list[dict],
    attention: bool = True,
    num_samples: int = 8,
    batch_size: int = 16,
    seed: int = 0,
    token_layer: int | None = None,
) -> Features:
    """Features of ``rows`` (dicts with ``image``, ``task``, ``instruction``) under ``model`` (NavVLA);
    ``token_layer``: the hidden layer of the instruction tokens' states (default
    ``backbone.hidden_layer``, the one the interface reads)."""
    from aqf.model.policy import representative_index, seeded_noise
    from aqf.model.sequence import SequenceBuilder, frame_array

    builder = SequenceBuilder(model.processor, model.backbone_cfg)
    tok = model.processor.tokenizer
    ids = model.ids
    merge = int(getattr(model.backbone.config.vision_config, "spatial_merge_size", 2))
    layer = model.backbone_cfg.hidden_layer if token_layer is None else token_layer
    acts, zs, ins, ims, toks, words, groups, atts, grids = [], [], [], [], [], [], [], [], []
    max_diff = 0.0
    default_impl = model.backbone.config._attn_implementation
    h = model.cfg.head
    for lo in range(0, len(rows), batch_size):
        chunk = rows[lo : lo + batch_size]
        batch = builder.collate([builder.encode(frame_array(r["image"]), r["task"], r["instruction"]) for r in chunk])
        inputs = {k: batch[k] for k in BACKBONE_INPUTS}
        try:
            if attention:
                ref = model.backbone(**inputs, output_hidden_states=True, logits_to_keep=1).hidden_states[layer]
                model.backbone.set_attn_implementation("eager")
            out = model.backbone(**inputs, output_hidden_states=True, output_attentions=attention, logits_to_keep=1)
        finally:
            if attention:
                model.backbone.set_attn_implementation(default_impl)
        hs = out.hidden_states[layer]
        if attention:
            max_diff = max(max_diff, float((hs - ref).abs().max()))
        pack = model.parse(batch["input_ids"], out, batch["attention_mask"], batch["image_grid_thw"])
        iface = model.interface(pack)
        noise = seeded_noise([seed * 100_003 + lo + i for i in range(len(chunk))], num_samples, h)
        samples = model.sample_from_latent(iface.z, num_samples, None, None, noise)
        best = representative_index(samples)
        acts.append(samples[torch.arange(len(chunk)), best].flatten(1).numpy())
        zs.append(iface.z.numpy())
        ins.append(iface.instruction_repr.numpy())
        ims.append(iface.image_repr.numpy())
        for b, r in enumerate(chunk):
            pos = pack.instruction_positions[b]
            tid = batch["input_ids"][b, pos].tolist()
            w = [tok.decode([t]) for t in tid]
            toks.append(hs[b, pos].float().numpy())
            words.append(w)
            groups.append([token_group(x, t in (ids.instr_start, ids.instr_end)) for x, t in zip(w, tid)])
            grids.append(_grid(batch["image_grid_thw"][b], merge))
            span = phrase_span(w, r["instruction"]) if attention else []
            if not span:
                atts.append(None)
                continue
            q = pos[torch.tensor(span)]
            img = pack.image_positions[b]
            per_layer = []
            for a in out.attentions:  # (B, heads, T, T): query x key
                m = a[b][:, q][:, :, img].float().mean(1)  # (heads, N_I)
                per_layer.append((m / m.sum(-1, keepdim=True).clamp_min(1e-12)).numpy())
            atts.append(np.stack(per_layer))
    if attention and max_diff > EAGER_TOLERANCE:
        raise AQFError(
            f"the eager attention pass differs from the default one by {max_diff:.2e} (> {EAGER_TOLERANCE}); "
            "attention maps would not describe the evaluated model"
        )
    return Features(
        np.concatenate(acts),
        np.concatenate(zs),
        np.concatenate(ins),
        np.concatenate(ims),
        toks,
        words,
        groups,
        atts,
        grids,
        max_diff,
    )
