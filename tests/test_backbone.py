"""The tiny Qwen2.5-VL backbone: tokenizer, checkpoints, sequence construction, parse_pack, losses,
decoding and the loading of local checkpoints."""

import numpy as np
import pytest
import torch

from aqf.errors import AQFError
from aqf.model.backbone import QWEN25_VL_3B, build_tiny, check_backbone_dir, load_backbone, qwen_config, save_backbone
from aqf.model.configuration_backbone import BackboneConfig
from aqf.model.decoding import generate_instructions
from aqf.model.losses import LanguageLossWeights, language_loss
from aqf.model.parse_pack import DetachFlags, build_parse_pack
from aqf.model.sequence import IGNORE, SequenceBuilder
from aqf.model.tokenizer import INSTR_END, INSTR_START, SPECIAL_TOKENS, check_tokenizer, token_ids

CFG = BackboneConfig(min_pixels=3136, max_pixels=19600)


@pytest.fixture(scope="module")
def bb():
    return build_tiny(CFG, seed=0)


@pytest.fixture(scope="module")
def saved(bb, tmp_path_factory):
    return save_backbone(bb, tmp_path_factory.mktemp("tiny"))


def frames(n, size=96, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for _ in range(n)]


def test_boundary_tokens_are_single_ids_and_survive_save_load(bb, saved):
    from transformers import AutoTokenizer

    tok2 = AutoTokenizer.from_pretrained(str(saved))
    for t in SPECIAL_TOKENS:
        assert len(bb.tokenizer.encode(t, add_special_tokens=False)) == 1
        assert tok2.convert_tokens_to_ids(t) == bb.tokenizer.convert_tokens_to_ids(t)
    assert token_ids(tok2) == bb.ids
    text = f"{INSTR_START}turn left{INSTR_END}"
    assert tok2.encode(text, add_special_tokens=False) == bb.tokenizer.encode(text, add_special_tokens=False)


def test_tokenizer_without_boundary_tokens_is_refused():
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    t = Tokenizer(models.BPE())
    t.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    t.train_from_iterator(
        ["turn left"],
        trainers.BpeTrainer(
            vocab_size=300,
            special_tokens=list(SPECIAL_TOKENS[:7]),
            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        ),
    )
    fast = PreTrainedTokenizerFast(tokenizer_object=t, pad_token="<|endoftext|>")
    with pytest.raises(AQFError, match="instruction boundary token <\\|instr_start\\|>"):
        check_tokenizer(fast)


def test_tiny_checkpoint_round_trip_gives_identical_logits(bb, saved):
    assert check_backbone_dir(saved)["model_type"] == "qwen2_5_vl"
    assert {"config.json", "model.safetensors", "tokenizer.json"} <= {p.name for p in saved.iterdir()}
    bb2 = load_backbone(saved, CFG)
    sb = SequenceBuilder(bb.processor, CFG)
    batch = sb.collate([sb.encode(f, "find the fridge", "turn left") for f in frames(2)])
    batch.pop("labels")
    with torch.no_grad():
        assert torch.equal(bb.model(**batch).logits, bb2.model(**batch).logits)


def test_bad_backbone_folders_are_clear_errors(tmp_path, saved):
    with pytest.raises(AQFError, match="is not a directory"):
        load_backbone(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(AQFError, match="no config.json"):
        load_backbone(tmp_path / "empty")
    (tmp_path / "bert").mkdir()
    (tmp_path / "bert" / "config.json").write_text('{"model_type": "bert"}')
    with pytest.raises(AQFError, match="'bert' checkpoint, not Qwen2.5-VL"):
        load_backbone(tmp_path / "bert")


def test_a_backbone_is_refused_with_other_sequence_settings_than_it_was_trained_with(bb, tmp_path):
    """save_backbone records the system turn and bridge it was trained with; loading it with others
    is an error naming the override that fits; folders without the record load as before."""
    import dataclasses
    import json

    out = save_backbone(bb, tmp_path / "trained", CFG)
    assert json.loads((out / "aqf_sequence.json").read_text()) == {
        "system_prompt": CFG.system_prompt,
        "bridge": CFG.bridge,
    }
    assert load_backbone(out, CFG).path == str(out)
    with pytest.raises(AQFError, match=r"trained with backbone.system_prompt = 'You are a navigation assistant.'") as e:
        load_backbone(out, dataclasses.replace(CFG, system_prompt=""))
    assert "--set 'backbone.system_prompt=You are a navigation assistant.'" in str(e.value)
    with pytest.raises(AQFError, match=r"backbone.bridge = ''"):
        load_backbone(out, dataclasses.replace(CFG, bridge="Go: "))
    assert load_backbone(out).path == str(out)  # no config given: only the model is asked for
    (out / "aqf_sequence.json").write_text("[1, 2")
    with pytest.raises(AQFError, match="aqf_sequence.json' is unreadable .*the backbone folder is damaged"):
        load_backbone(out, CFG)
    (out / "aqf_sequence.json").write_text("[1, 2]")
    with pytest.raises(AQFError, match="aqf_sequence.json' is not a JSON object"):
        load_backbone(out, CFG)
    (out / "aqf_sequence.json").unlink()  # an older folder, or a downloaded Qwen2.5-VL: not checked
    load_backbone(out, dataclasses.replace(CFG, system_prompt=""))


def test_labels_cover_exactly_the_instruction_span(bb):
    sb = SequenceBuilder(bb.processor, CFG)
    e = sb.encode(frames(1)[0], "find the fridge", "veer slightly left")
    sup = (e.labels != IGNORE).nonzero().flatten()
    ids = bb.ids
    assert int(e.input_ids[sup[0]]) == ids.instr_start and int(e.input_ids[sup[-1]]) == ids.instr_end
    assert bb.tokenizer.decode(e.input_ids[sup]) == f"{INSTR_START}veer slightly left{INSTR_END}"
    assert (sup == torch.arange(sup[0], sup[-1] + 1)).all()  # one contiguous span
    assert torch.equal(e.labels[sup], e.input_ids[sup])
    cap = sb.encode(frames(1)[0], "what do you see?", "a sofa ahead", kind="caption")
    assert bb.tokenizer.decode(cap.input_ids[cap.labels != IGNORE]) == "a sofa ahead<|im_end|>"


def test_the_builders_frame_path_gives_the_processors_values_bit_for_bit(bb):
    """The builder skips the processor's call (its own PIL resize, lookup-table normalisation,
    cached token ids); frames that need a resize or none must both equal its output exactly."""
    from PIL import Image

    sb = SequenceBuilder(bb.processor, CFG)
    rng = np.random.default_rng(3)
    cases = [((140, 140, 3), True), ((112, 168, 3), True), ((224, 224, 3), False), ((200, 150, 3), False)]
    cases += [((30, 44, 3), False)]  # up to the 3,136 px minimum; the others fit or shrink into 19,600
    for (shape, fast), task in zip(cases * 2, ["find the fridge"] * 5 + ["go to the chair"] * 5):
        rgb = rng.integers(0, 256, shape, dtype=np.uint8)
        assert (sb._patcher.target_size(*shape[:2]) == shape[:2]) == fast
        for enc in (sb.encode_prompt(rgb, task), sb.encode_prompt(rgb, task)):  # the second from the cache
            ref = bb.processor(text=[sb.prompt_text(task)], images=[Image.fromarray(rgb)], return_tensors="pt")
            assert enc.pixel_values.dtype == ref["pixel_values"].dtype
            assert torch.equal(enc.pixel_values, ref["pixel_values"])
            assert torch.equal(enc.input_ids, ref["input_ids"][0])
            assert torch.equal(enc.mm_token_type_ids, ref["mm_token_type_ids"][0])
            assert torch.equal(enc.image_grid_thw, ref["image_grid_thw"])
        full = sb.encode(rgb, task, "veer slightly left")
        ref = bb.processor(
            text=[sb.prompt_text(task) + sb.instruction_target("veer slightly left")],
            images=[Image.fromarray(rgb)],
            return_tensors="pt",
        )
        assert torch.equal(full.input_ids, ref["input_ids"][0]) and torch.equal(full.pixel_values, ref["pixel_values"])
        # the frame at the processor's size gives the original's pixel values (what the encode cache keeps)
        small = sb.processor_frame(rgb)
        assert small.dtype == np.uint8 and small.shape[:2] == tuple(sb._patcher.target_size(*shape[:2]))
        assert torch.equal(sb.pixel_values(small), full.pixel_values)
    # cached ids are handed out as copies: editing one encoding leaves the next intact
    rgb = rng.integers(0, 256, (140, 140, 3), dtype=np.uint8)
    a = sb.encode_prompt(rgb, "find the fridge")
    a.input_ids[:] = 0
    assert int(sb.encode_prompt(rgb, "find the fridge").input_ids.sum()) > 0


def test_sequence_and_image_errors(bb):
    sb = SequenceBuilder(bb.processor, BackboneConfig(min_pixels=3136, max_pixels=19600, max_length=40))
    with pytest.raises(AQFError, match="exceeds backbone.max_length = 40"):
        sb.encode(frames(1, size=224)[0], "find the fridge", "turn left")
    from PIL import Image

    with pytest.raises(AQFError, match="must be RGB, got mode L"):
        sb.encode_prompt(Image.new("L", (64, 64)), "find the fridge")
    with pytest.raises(AQFError, match="shape \\(H, W, 3\\)"):
        sb.encode_prompt(np.zeros((64, 64), np.uint8), "find the fridge")


# ----------------------------------------------------------------------------- parse_pack
def _hand_built(ids, pad_left: bool):
    """Two sequences of different length; hidden state at position t of row b = 100 b + t."""
    a = [
        ids.im_start,
        20,
        ids.vision_start,
        ids.image,
        ids.image,
        ids.image,
        ids.vision_end,
        21,
        22,
        ids.instr_start,
        30,
        31,
        ids.instr_end,
        ids.im_end,
    ]
    b = [
        ids.im_start,
        ids.vision_start,
        ids.image,
        ids.image,
        ids.image,
        ids.vision_end,
        23,
        ids.instr_start,
        32,
        ids.instr_end,
    ]
    T = len(a)
    rows, masks = [], []
    for seq in (a, b):
        pad = [ids.pad] * (T - len(seq))
        rows.append(pad + seq if pad_left else seq + pad)
        masks.append([0] * len(pad) + [1] * len(seq) if pad_left else [1] * len(seq) + [0] * len(pad))
    x = torch.tensor(rows)
    hidden = (100 * torch.arange(2)[:, None] + torch.arange(T)[None]).float()[..., None].repeat(1, 1, 4)
    feats = [torch.full((3, 4), 7.0), torch.full((3, 4), 8.0)]
    return x, torch.tensor(masks), hidden, feats, len(a) - len(b)


@pytest.mark.parametrize("pad_left", [False, True])
@pytest.mark.parametrize("boundaries", [True, False])
def test_parse_pack_selects_the_expected_positions(bb, pad_left, boundaries):
    ids = bb.ids
    x, mask, hidden, feats, shift = _hand_built(ids, pad_left)
    p = build_parse_pack(x, hidden, feats, ids, attention_mask=mask, include_boundaries=boundaries)
    off = shift if pad_left else 0
    want_img = [[3, 4, 5], [2 + off, 3 + off, 4 + off]]
    want_ins = [[9, 10, 11, 12], [7 + off, 8 + off, 9 + off]] if boundaries else [[10, 11], [8 + off]]
    assert [t.tolist() for t in p.image_positions] == want_img
    assert [t.tolist() for t in p.instruction_positions] == want_ins
    for b in range(2):
        n = len(want_ins[b])
        assert p.instruction_mask[b].tolist() == [True] * n + [False] * (p.instruction.shape[1] - n)
        assert p.instruction[b, :n, 0].tolist() == [100 * b + t for t in want_ins[b]]
        assert p.image_latent[b, :, 0].tolist() == [100 * b + t for t in want_img[b]]
    assert p.image_tokens[0, 0, 0] == 7 and p.image_tokens[1, 0, 0] == 8 and p.has_end.all() and p.has_start.all()


def test_parse_pack_keeps_the_merged_image_grid_and_checks_it(bb):
    from aqf.model.parse_pack import merged_image_grid

    x, mask, hidden, feats, _ = _hand_built(bb.ids, False)
    grid = merged_image_grid(torch.tensor([[1, 2, 6], [1, 6, 2]]), 2)  # 1 x 3 and 3 x 1 merged tokens
    assert grid.tolist() == [[1, 3], [3, 1]]
    p = build_parse_pack(x, hidden, feats, bb.ids, attention_mask=mask, image_grid=grid)
    assert p.image_grid.tolist() == [[1, 3], [3, 1]]
    with pytest.raises(AQFError, match="3 visual tokens but a 2 x 2 merged grid"):
        build_parse_pack(x, hidden, feats, bb.ids, attention_mask=mask, image_grid=torch.tensor([[1, 3], [2, 2]]))
    with pytest.raises(AQFError, match="not divisible by the merge size"):
        merged_image_grid(torch.tensor([[1, 3, 6]]), 2)
    with pytest.raises(AQFError, match="one frame per image"):
        merged_image_grid(torch.tensor([[2, 2, 6]]), 2)


def test_parse_pack_without_end_marker_runs_to_the_last_token(bb):
    ids = bb.ids
    x = torch.tensor([[ids.vision_start, ids.image, ids.vision_end, ids.instr_start, 30, 31, ids.pad]])
    p = build_parse_pack(
        x, torch.randn(1, 7, 4), [torch.zeros(1, 4)], ids, attention_mask=torch.tensor([[1] * 6 + [0]])
    )
    assert p.instruction_positions[0].tolist() == [3, 4, 5] and not bool(p.has_end[0])


def test_detach_flags_stop_gradient_to_the_flagged_parts(bb):
    ids = bb.ids
    x, mask, hidden, feats, _ = _hand_built(ids, False)
    hidden = hidden.clone().requires_grad_(True)
    feats = [f.clone().requires_grad_(True) for f in feats]
    p = build_parse_pack(x, hidden, feats, ids, attention_mask=mask, detach=DetachFlags(instruction=True))
    (p.instruction.sum() + p.image_latent.sum() + p.image_tokens.sum()).backward()
    g = hidden.grad[0, :, 0]
    assert g[[3, 4, 5]].tolist() == [1.0, 1.0, 1.0]  # image latent still gets gradient
    assert g[[9, 10, 11, 12]].abs().sum() == 0  # the detached instruction side does not
    assert feats[0].grad.abs().sum() > 0
    feats2 = [f.detach().clone().requires_grad_(True) for f in feats]
    p2 = build_parse_pack(
        x,
        hidden.detach().clone().requires_grad_(True),
        feats2,
        ids,
        attention_mask=mask,
        detach=DetachFlags(image=True),
    )
    assert not p2.image_tokens.requires_grad and p2.instruction.requires_grad


def test_detached_image_tokens_leave_the_vision_tower_without_gradient(bb):
    """Through the real model: a loss on the pack's image parts reaches the vision tower, unless
    they are detached (the instruction side still depends on the image through the LM's attention,
    which is why gradient routing also freezes parameters)."""
    model = bb.model
    sb = SequenceBuilder(bb.processor, CFG)
    batch = sb.collate([sb.encode(f, "find the fridge", "turn left") for f in frames(2)])
    batch.pop("labels")
    for flags, expect_grad in ((DetachFlags(image=True, image_latent=True), False), (DetachFlags(), True)):
        model.zero_grad(set_to_none=True)
        out = model(**batch, output_hidden_states=True)
        p = build_parse_pack(
            batch["input_ids"],
            out.hidden_states[-1],
            list(out.image_outputs.pooler_output),
            bb.ids,
            attention_mask=batch["attention_mask"],
            detach=flags,
        )
        (p.image_tokens.sum() + p.image_latent.sum() + 0.0 * p.instruction.sum()).backward()
        has = any(q.grad is not None and q.grad.abs().sum() > 0 for q in model.model.visual.parameters())
        assert has == expect_grad


# ----------------------------------------------------------------------------- decoding
def _two_prompts(bb):
    sb = SequenceBuilder(bb.processor, CFG)
    return sb.collate(
        [sb.encode_prompt(f, p) for f, p in zip(frames(2, seed=1), ["find the fridge", "go to the chair on the left"])],
        padding_side="left",
    )


def _teacher_forced(bb, g, batch):
    with torch.no_grad():
        return bb.model(
            input_ids=g.sequences,
            attention_mask=g.attention_mask,
            pixel_values=batch["pixel_values"],
            image_grid_thw=batch["image_grid_thw"],
            mm_token_type_ids=(g.sequences == bb.ids.image).long(),
            output_hidden_states=True,
        )


@pytest.mark.parametrize("layer", [-1, 0])
def test_hidden_states_from_generation_match_a_teacher_forced_forward(bb, layer):
    batch = _two_prompts(bb)
    g = generate_instructions(
        bb.model, bb.tokenizer, batch, max_new_tokens=6, keep_hidden=True, stop_at_end=False, layer=layer
    )
    assert g.generated.shape == (2, 6) and len(g.texts) == 2
    assert all(isinstance(o, bool) for o in g.ood)  # random model: OOD, no crash
    out = _teacher_forced(bb, g, batch)
    m = g.attention_mask.bool()
    torch.testing.assert_close(g.hidden[m], out.hidden_states[layer][m], atol=1e-4, rtol=1e-4)
    ref = build_parse_pack(
        g.sequences,
        out.hidden_states[layer],
        list(out.image_outputs.pooler_output),
        bb.ids,
        attention_mask=g.attention_mask,
        generated_from=g.prompt_length,
    )
    torch.testing.assert_close(g.pack.instruction, ref.instruction, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(g.pack.image_tokens, ref.image_tokens)


def test_generation_reads_the_image_latent_at_its_own_layer(bb):
    """``image_layer`` (backbone.image_latent_layer): the pack's image latent is that layer's prefill
    state at the image positions, the instruction side stays at ``layer``."""
    batch = _two_prompts(bb)
    g = generate_instructions(
        bb.model, bb.tokenizer, batch, max_new_tokens=4, stop_at_end=False, layer=0, image_layer=-1
    )
    out = _teacher_forced(bb, g, batch)
    ref = build_parse_pack(
        g.sequences,
        out.hidden_states[0],
        list(out.image_outputs.pooler_output),
        bb.ids,
        attention_mask=g.attention_mask,
        generated_from=g.prompt_length,
        image_hidden=out.hidden_states[-1],
    )
    torch.testing.assert_close(g.pack.image_latent, ref.image_latent, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(g.pack.instruction, ref.instruction, atol=1e-4, rtol=1e-4)
    same = generate_instructions(bb.model, bb.tokenizer, batch, max_new_tokens=4, stop_at_end=False, layer=0)
    # at the embedding layer the latent is the encoder's output itself; the last layer's is not
    torch.testing.assert_close(same.pack.image_latent, same.pack.image_tokens)
    assert not torch.allclose(g.pack.image_latent, same.pack.image_latent)


@pytest.mark.parametrize("layer, feed_last, forwards", [(-1, False, 3), (0, False, 2), (0, True, 3)])
def test_generation_read_at_the_embedding_layer_skips_the_last_tokens_forward(bb, layer, feed_last, forwards):
    """The last token is fed only for its hidden state; at the embedding layer that is its
    embedding, so generation ends without that forward and gives the same states."""
    batch = _two_prompts(bb)
    end = bb.ids.instr_end
    calls = []

    def end_after_one_token(_module, _args, logits):
        calls.append(1)
        if len(calls) >= 2:  # prefill, then one decode step: E_S next
            logits = logits.clone()
            logits[..., end] += 1e4
        return logits

    handle = bb.model.lm_head.register_forward_hook(end_after_one_token)
    try:
        g = generate_instructions(
            bb.model, bb.tokenizer, batch, max_new_tokens=6, keep_hidden=True, layer=layer, feed_last_token=feed_last
        )
    finally:
        handle.remove()
    assert len(calls) == forwards
    assert g.generated.shape == (2, 2) and (g.generated[:, -1] == end).all()
    out = _teacher_forced(bb, g, batch)
    m = g.attention_mask.bool()
    torch.testing.assert_close(g.hidden[m], out.hidden_states[layer][m], atol=1e-4, rtol=1e-4)


# ----------------------------------------------------------------------------- losses
def test_format_and_margin_terms():
    V, ids = 12, (7, 8)
    labels = torch.tensor([[-100, -100, 7, 3, 8]])
    logits = torch.zeros(1, 5, V)
    logits[0, 1, 7] = 10.0  # B_S predicted with a big margin
    low = language_loss(logits, labels, *ids, LanguageLossWeights(margin_weight=1.0, margin=2.0))
    assert low.margin.item() == 0.0
    logits[0, 1, 5] = 9.5  # a competitor within the margin
    high = language_loss(logits, labels, *ids, LanguageLossWeights(margin_weight=1.0, margin=2.0))
    assert high.margin.item() == pytest.approx(1.5)
    fmt = language_loss(logits, labels, *ids, LanguageLossWeights(format_weight=1.0, start_weight=1.0, end_weight=0.0))
    ce_start = torch.nn.functional.cross_entropy(logits[0, 1:2], torch.tensor([7]))
    assert fmt.format.item() == pytest.approx(ce_start.item(), rel=1e-5)
    plain = language_loss(logits, labels, *ids)
    assert plain.total.item() == pytest.approx(plain.token.item())


# ----------------------------------------------------------------------------- shapes and LoRA
def test_real_3b_shapes_without_weights(bb):
    from transformers import Qwen2_5_VLForConditionalGeneration

    cfg = qwen_config(bb.tokenizer, "qwen2.5-vl-3b")
    assert cfg.text_config.hidden_size == 2048 and cfg.vision_config.depth == 32
    with torch.device("meta"):
        m = Qwen2_5_VLForConditionalGeneration(cfg)
    n = sum(p.numel() for p in m.parameters())
    assert 3.6e9 < n < 3.9e9, n  # Qwen2.5-VL-3B: 3.75 B parameters
    assert QWEN25_VL_3B["text"]["num_hidden_layers"] == 36
    assert cfg.text_config.rope_parameters["rope_theta"] == 1e6  # the real model's theta


def test_tiny_shape_sets_the_mrope_theta(bb):
    """The tiny preset's low theta (see TinyShape.rope_theta) reaches the HF config; bad values are refused."""
    from aqf.model.configuration_backbone import TinyShape

    assert qwen_config(bb.tokenizer, TinyShape(rope_theta=50.0)).text_config.rope_parameters["rope_theta"] == 50.0
    assert bb.model.config.text_config.rope_parameters["rope_theta"] == TinyShape().rope_theta
    with pytest.raises(AQFError, match="rope_theta must be > 1"):
        TinyShape(rope_theta=0.5)


def test_lora_adapts_only_the_language_model(bb):
    from aqf.model.backbone import apply_lora
    from aqf.model.configuration_backbone import LoRAConfig

    model = build_tiny(CFG, seed=1).model
    peft_model = apply_lora(model, BackboneConfig(lora=LoRAConfig(enabled=True, r=4)))
    trainable = [n for n, p in peft_model.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    assert not any("visual" in n for n in trainable)


def test_pixel_values_want_a_resized_frame(bb):
    sb = SequenceBuilder(bb.processor, CFG)
    with pytest.raises(AQFError, match=r"a 200 x 150 frame does not tile into 28 x 28 patches: pass a resized frame"):
        sb.pixel_values(np.zeros((200, 150, 3), dtype=np.uint8))


def test_a_resized_frame_is_patchified_as_the_original_where_resizing_is_not_idempotent(bb):
    """With min_pixels == max_pixels a resized frame can resize again (56 x 84 -> 28 x 56): the
    cache's frame is patchified, never resized, so its pixel values stay the processor's."""
    from aqf.model.processor import build_processor

    proc = build_processor(bb.tokenizer, 3136, 3136)
    sb = SequenceBuilder(proc, BackboneConfig(min_pixels=3136, max_pixels=3136))
    rgb = np.random.default_rng(5).integers(0, 256, (40, 80, 3), dtype=np.uint8)
    small = sb.processor_frame(rgb)
    assert sb._patcher.target_size(*small.shape[:2]) != small.shape[:2]  # resizing again would move it
    assert torch.equal(sb.pixel_values(small), sb.encode(rgb, "find the fridge", "turn left").pixel_values)
    # encode given that frame (the policy dataset's path: one resize per row) is the same encoding
    a, b = sb.encode(rgb, "find the fridge", "turn left"), sb.encode(rgb, "find the fridge", "turn left", frame=small)
    for k in ("input_ids", "labels", "mm_token_type_ids", "pixel_values", "image_grid_thw"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k


def test_the_prompt_is_templated_and_tokenized_once_per_task(bb, monkeypatch):
    """A row's prompt (chat template, then its ids for the prefix check) is kept per task text and
    visual-token count: a second row of the same task neither renders nor tokenizes it again, and
    its encoding is the processor's, bit for bit."""
    from PIL import Image

    sb = SequenceBuilder(bb.processor, CFG)
    rgb = np.random.default_rng(6).integers(0, 256, (140, 140, 3), dtype=np.uint8)
    first = sb.encode(rgb, "find the fridge", "turn left")
    calls = []
    real_template, real_tok = bb.tokenizer.apply_chat_template, type(bb.tokenizer).__call__
    monkeypatch.setattr(
        bb.tokenizer, "apply_chat_template", lambda *a, **k: calls.append("t") or real_template(*a, **k)
    )
    monkeypatch.setattr(
        type(bb.tokenizer), "__call__", lambda self, *a, **k: calls.append("i") or real_tok(self, *a, **k)
    )
    again = sb.encode(rgb, "find the fridge", "turn left")
    assert calls == []  # from the caches (the (text, tokens) ids too)
    other = sb.encode(rgb, "find the fridge", "turn right")  # new text: the processor runs, the prompt is kept
    assert "t" not in calls
    ref = bb.processor(
        text=[sb.prompt_text("find the fridge") + sb.instruction_target("turn right")],
        images=[Image.fromarray(rgb)],
        return_tensors="pt",
    )
    assert torch.equal(other.input_ids, ref["input_ids"][0]) and torch.equal(
        other.labels[-3:], ref["input_ids"][0][-3:]
    )
    assert torch.equal(first.input_ids, again.input_ids) and torch.equal(first.labels, again.labels)
    with pytest.raises(AQFError, match="the task text contains the special token"):
        sb.encode(rgb, "find the <|im_end|> fridge", "turn left")  # a new, bad task text is still checked
