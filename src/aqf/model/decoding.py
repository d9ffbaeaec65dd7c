"""Instruction decoding with parse_pack from the hidden states of the generation itself.

One prefill forward over the prompt (image included) fills the KV cache; each decode step feeds one
token and keeps its hidden state, so the pack is assembled from hidden states collected during
generation — no second forward over prompt and instruction. Decoding stops at E_S (after feeding
it, so that its hidden state is in the pack) or at ``max_new_tokens``. The text between B_S and E_S
goes through the instruction grammar; a missing boundary or a string outside the grammar is
reported as OOD, never raised.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from aqf.data.grammar import Instruction, normalize, parse
from aqf.model.modeling_vla import hidden_state_index
from aqf.model.parse_pack import DetachFlags, ParsePack, build_parse_pack, merged_image_grid
from aqf.model.tokenizer import token_ids


@dataclass
class Generation:
    texts: list[str]  # decoded instruction text (between B_S and E_S)
    instructions: list[Instruction | None]
    ood: list[bool]
    sequences: torch.Tensor  # (B, T_prompt + n) prompt (left padded) + generated tokens
    attention_mask: torch.Tensor  # (B, T_prompt + n)
    prompt_length: int
    pack: ParsePack | None
    hidden: torch.Tensor | None  # (B, T_prompt + n, D) the chosen layer, when kept

    @property
    def generated(self) -> torch.Tensor:
        return self.sequences[:, self.prompt_length :]


def _pick(logits: torch.Tensor, do_sample: bool, temperature: float, gen: torch.Generator | None) -> torch.Tensor:
    if not do_sample:
        return logits.argmax(-1)
    probs = torch.softmax(logits.float() / max(temperature, 1e-5), dim=-1)
    return torch.multinomial(probs, 1, generator=gen).squeeze(-1)


def _rope_deltas(model) -> torch.Tensor:
    """The M-RoPE offsets the prefill stored on the Qwen2.5-VL model (also inside a PEFT wrapper)."""
    for m in model.modules():
        if getattr(m, "rope_deltas", None) is not None:
            return m.rope_deltas
    raise RuntimeError("the backbone has no rope_deltas after the prefill (not a Qwen2.5-VL model?)")


def _decode_positions(model, attn: torch.Tensor) -> torch.Tensor:
    """(3, B, 1) M-RoPE positions of the token fed at this decode step: text positions continue
    from the prompt's (real tokens counted by the attention mask) plus the image's offset."""
    pos = (attn.long().cumsum(-1) - 1)[:, -1:]
    pos = pos + _rope_deltas(model).to(pos.device)
    return pos[None].expand(3, -1, -1)


def _is_embedding_layer(model, layer: int) -> bool:
    """Whether ``hidden_states[layer]`` is the embedding layer's output (index 0 of the
    ``num_hidden_layers + 1`` states)."""
    cfg = getattr(model.config, "text_config", model.config)
    return hidden_state_index(layer, int(cfg.num_hidden_layers)) == 0


@torch.no_grad()
def generate_instructions(
    model,
    tokenizer,
    batch: dict[str, torch.Tensor],
    max_new_tokens: int = 24,
    do_sample: bool = False,
    temperature: float = 1.0,
    seed: int | None = None,
    layer: int = -1,
    image_layer: int | None = None,
    include_boundaries: bool = True,
    build_pack: bool = True,
    keep_hidden: bool = False,
    detach: DetachFlags = DetachFlags(),
    stop_at_end: bool = True,
    timings: dict | None = None,
    image_encoder=None,
    feed_last_token: bool = False,
) -> Generation:
    """Generates one instruction per row of a left-padded prompt batch (see the module docstring).

    ``stop_at_end=False`` always generates ``max_new_tokens`` tokens (for latency benchmarks).
    ``timings``, when given, receives ``prefill_s``, ``decode_s`` (and ``decode_tokens``) and
    ``parse_pack_s`` (wall seconds; add a synchronisation on a GPU for exact numbers).

    ``image_encoder``, when given, maps the batch's ``pixel_values`` to the merged visual tokens
    (N, D) in place of the backbone's own vision tower (e.g. a compiled
    :class:`~aqf.model.vision_runner.FixedGridVisionEncoder` for one robot's camera); the tokens
    reach the language model and the pack exactly as the tower's would.

    ``feed_last_token`` feeds the last token even where its hidden state is its embedding (``layer``
    0): the same result one forward later, to time the forward that is otherwise skipped.

    ``image_layer`` (``backbone.image_latent_layer``): the layer whose prefill states at the image
    positions are the pack's image latent; None takes it from ``layer``."""
    clock = time.perf_counter
    t0 = clock()
    ids = token_ids(tokenizer)
    tok_pad = ids.pad
    input_ids, attn = batch["input_ids"], batch["attention_mask"]
    B, T = input_ids.shape
    dev = input_ids.device
    gen = torch.Generator(device=dev).manual_seed(int(seed)) if (do_sample and seed is not None) else None
    if image_encoder is None:
        vision = {"pixel_values": batch["pixel_values"]}
    else:
        from aqf.model.vision_runner import encoder_outputs

        tokens = image_encoder(batch["pixel_values"])
        merge = int(model.config.vision_config.spatial_merge_size)
        vision = {"mm_encoder_outputs": encoder_outputs(tokens, batch["image_grid_thw"], merge)}
    out = model(
        input_ids=input_ids,
        attention_mask=attn,
        **vision,
        image_grid_thw=batch["image_grid_thw"],
        mm_token_type_ids=batch["mm_token_type_ids"],
        use_cache=True,
        output_hidden_states=True,
    )
    image_features = list(out.image_outputs.pooler_output)
    hs = [out.hidden_states[layer]]
    # the image positions are in the prompt, so the prefill holds every state of the latent
    image_hidden = None
    if image_layer is not None:
        n = len(out.hidden_states) - 1
        if hidden_state_index(image_layer, n) != hidden_state_index(layer, n):
            image_hidden = out.hidden_states[image_layer]
    cache, logits = out.cache, out.logits[:, -1]
    t1 = clock()
    done = torch.zeros(B, dtype=torch.bool, device=dev)
    new = []
    embed = model.get_input_embeddings() if _is_embedding_layer(model, layer) and not feed_last_token else None
    for step in range(max_new_tokens):
        nxt = torch.where(
            done, torch.full_like(done, tok_pad, dtype=torch.long), _pick(logits, do_sample, temperature, gen)
        )
        new.append(nxt)
        attn = torch.cat([attn, (~done).long()[:, None]], dim=1)
        if stop_at_end:
            done = done | (nxt == ids.instr_end) | (nxt == ids.im_end)
        if embed is not None and (step == max_new_tokens - 1 or bool(done.all())):
            # the last token is fed only for its hidden state (its logits pick nothing); at the
            # embedding layer that state is the token's embedding (Qwen2.5-VL does not scale it),
            # so the forward is skipped: one of a control step's 3-7 decode forwards (tested
            # equal to the forward's states)
            hs.append(embed(nxt[:, None]))
            break
        out = model(
            input_ids=nxt[:, None],
            attention_mask=attn,
            cache=cache,
            use_cache=True,
            output_hidden_states=True,
            position_ids=_decode_positions(model, attn),
        )
        hs.append(out.hidden_states[layer])
        cache, logits = out.cache, out.logits[:, -1]
        if bool(done.all()):
            break
    t2 = clock()
    gen_ids = torch.stack(new, 1) if new else input_ids.new_zeros((B, 0))
    seqs = torch.cat([input_ids, gen_ids], 1)
    hidden = torch.cat(hs, 1)
    bodies, ood = [], []
    for b in range(B):
        row = gen_ids[b].tolist()
        has_start = ids.instr_start in row
        s = row.index(ids.instr_start) + 1 if has_start else 0
        has_end = ids.instr_end in row[s:]
        e = row.index(ids.instr_end, s) if has_end else len(row)
        bodies.append([t for t in row[s:e] if t != tok_pad])
        ood.append(not (has_start and has_end))
    decoded = [tokenizer.decode(t, skip_special_tokens=False) for t in bodies]
    instrs = [None if bad else parse(text) for text, bad in zip(decoded, ood)]
    ood = [i is None for i in instrs]
    pack = None
    if build_pack:
        pack = build_parse_pack(
            seqs,
            hidden,
            image_features,
            ids,
            attention_mask=attn,
            include_boundaries=include_boundaries,
            detach=detach,
            generated_from=T,
            image_hidden=image_hidden,
            image_grid=merged_image_grid(batch["image_grid_thw"], int(model.config.vision_config.spatial_merge_size)),
        )
    if timings is not None:
        timings["prefill_s"] = timings.get("prefill_s", 0.0) + (t1 - t0)
        timings["decode_s"] = timings.get("decode_s", 0.0) + (t2 - t1)
        timings["decode_tokens"] = timings.get("decode_tokens", 0) + len(new)
        timings["parse_pack_s"] = timings.get("parse_pack_s", 0.0) + (clock() - t2)
    return Generation(
        [normalize(t) for t in decoded], instrs, ood, seqs, attn, T, pack, hidden if keep_hidden else None
    )
