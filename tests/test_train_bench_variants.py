"""``aqf bench train --variants``: one change at a time against the configured training step, each
restored afterwards, and the table's speedups relative to the configured step of the same round."""

import copy
import re

import pytest
import torch

from aqf.config import load_config
from aqf.model.backbone import backbone_from_config
from aqf.model.modeling_vla import NavVLA
from aqf.model.sequence import SequenceBuilder
from aqf.train.bench import _batch
from aqf.train.bench_variants import VARIANTS, _step_fn, _variant, is_variant, step_variants, variant_lines
from small import SMALL_MODEL


@pytest.fixture(scope="module")
def small():
    cfg = load_config("tiny", SMALL_MODEL)
    bb = backbone_from_config(cfg.backbone, seed=0)
    model = NavVLA(bb, copy.deepcopy(cfg.policy), "full_update", cfg.backbone, seed=0).train()
    model.r_loss_weight = 0.5
    builder = SequenceBuilder(bb.processor, cfg.backbone)

    def make_batches(m, a, backbone_cfg=None):
        b = builder if backbone_cfg is None else SequenceBuilder(bb.processor, backbone_cfg)
        return [_batch(b, m, 56, 56, i, cfg.policy.head.horizon) for i in range(a)]

    return cfg, model, make_batches


def test_every_variant_is_timed_and_the_model_is_left_as_it_was(small):
    cfg, model, make_batches = small
    before = {k: v.clone() for k, v in model.state_dict().items()}
    grads = {n: p.requires_grad for n, p in model.named_parameters()}
    draws, threads = model.cfg.head.noise_draws, torch.get_num_threads()
    names = tuple(v for v in VARIANTS if not v.startswith("compile"))  # compiling takes minutes on 2 cores
    table = step_variants(model, make_batches, 2, 2, steps=1, repeats=1, tp=cfg.train.policy, names=names)
    assert list(table) == list(names)
    for v, row in table.items():
        assert "failed" not in row, (v, row)
        assert row["step_s"] > 0 and len(row["runs"]) == 1
    assert table["as_configured"]["speedup"] == 1.0
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, before[k])
    assert {n: p.requires_grad for n, p in model.named_parameters()} == grads
    assert model.cfg.head.noise_draws == draws and torch.get_num_threads() == threads
    assert model.routing.name == "full_update"
    assert all(p.grad is None for p in model.parameters())
    lines = variant_lines(table)
    assert any(line.strip().startswith("cached_features") for line in lines)


def test_each_change_is_applied_inside_and_undone_after(small):
    _, model, make_batches = small
    vision = [p for _, p in model.parameter_groups()["vision_encoder"]]
    assert vision
    with _variant(model, "noise_draws=1"):
        assert model.cfg.head.noise_draws == 1
    with _variant(model, "vision_frozen"):
        assert not any(p.requires_grad for p in vision)
    assert all(p.requires_grad for p in vision)
    with _variant(model, "action_update_blocked"):
        assert model.routing.detach.instruction and model.routing.detach.image
    with _variant(model, "micro_batch=4") as micro:
        assert micro == 4
    with pytest.raises(ValueError, match="unknown training-step variant 'warp=9'"):
        with _variant(model, "warp=9"):
            pass
    assert model.cfg.head.noise_draws == 8 and model.routing.name == "full_update"
    with _variant(model, "compile"):  # wrapping is lazy: nothing compiles until a call
        assert "forward" in vars(model.interface) and "forward" in vars(model.head.denoiser)
    # no variant leaves an instance-level forward behind (compile sets one and removes it)
    assert "forward" not in vars(model.interface) and "forward" not in vars(model.head.denoiser)
    grid = make_batches(2, 1)[0]["image_grid_thw"]
    lm, encoder = model.backbone.model.language_model, model.shared_grid_encoder(grid, "cpu")
    assert encoder is not None
    with _variant(model, "compile=all", grid):
        assert all("forward" in vars(m) for m in (model.interface, model.head.denoiser, lm, encoder))
    assert not any("forward" in vars(m) for m in (model.interface, model.head.denoiser, lm, encoder))
    with _variant(model, "eager"):  # nothing changes on the model: the step runs under force_eager
        assert not any("forward" in vars(m) for m in (model.interface, model.head.denoiser, lm, encoder))
    marker = model.interface.forward  # a configured compile's forward survives a compile variant
    model.interface.forward = marker
    try:
        with _variant(model, "compile", grid):
            assert model.interface.forward is not marker
        assert model.interface.forward is marker
    finally:
        del model.interface.forward
    # exactly the named parts compiled, the others eager - a configured compile's forward included
    model.interface.forward = marker
    try:
        with _variant(model, "compile=language_model+vision_tower", grid):
            assert "forward" in vars(lm) and "forward" in vars(encoder)
            assert "forward" not in vars(model.interface) and "forward" not in vars(model.head.denoiser)
        assert model.interface.forward is marker and "forward" not in vars(lm)
    finally:
        del model.interface.forward
    assert is_variant("compile=denoiser+interface") and not is_variant("compile=lm") and not is_variant("compile=")
    with _variant(model, "vision_runner=tower"):
        assert model.shared_grid_encoder(grid, "cpu") is None
    assert model.backbone_cfg.vision_runner == "auto" and model.shared_grid_encoder(grid, "cpu") is encoder
    for bad in ("compile=some", "compile=denoiser+denoiser", "adamw=sgd"):
        with pytest.raises(ValueError, match=re.escape(f"unknown training-step variant '{bad}'")):
            with _variant(model, bad):
                pass


def test_the_system_prompt_variants_encode_their_batches_with_and_without_the_system_turn(small):
    """system_prompt=on / off change what the language model sees: the same rows with the default
    system turn are longer by its tokens, and the model's sequence settings come back afterwards."""
    from aqf.model.configuration_backbone import DEFAULT_SYSTEM_PROMPT

    _, model, make_batches = small
    before = model.backbone_cfg
    lengths = {}
    for v in ("system_prompt=on", "system_prompt=off"):
        with _variant(model, v):
            lengths[v] = make_batches(2, 1, model.backbone_cfg)[0]["input_ids"].shape[1]
            assert model.backbone_cfg.system_prompt == (DEFAULT_SYSTEM_PROMPT if v.endswith("on") else "")
        assert model.backbone_cfg is before
    tok = model.processor.tokenizer
    turn = tok.apply_chat_template([{"role": "system", "content": DEFAULT_SYSTEM_PROMPT}], tokenize=False)
    assert lengths["system_prompt=on"] - lengths["system_prompt=off"] == len(tok(turn)["input_ids"])
    with pytest.raises(ValueError, match="unknown training-step variant 'system_prompt=maybe'"):
        with _variant(model, "system_prompt=maybe"):
            pass


def test_cached_features_steps_never_run_the_backbone_and_train_only_interface_and_head(small):
    """What the cached-features variant saves is checked by what it runs, not by a clock (a timing
    comparison flakes on a shared 2-core machine)."""
    _, model, make_batches = small
    state = copy.deepcopy(model.state_dict())
    calls = []
    hook = model.backbone.register_forward_hook(lambda *_: calls.append(1))
    try:
        step = _step_fn(model, "cached_features", make_batches(2, 2), 1.0, 1e-3)
        encoded = len(calls)
        assert encoded == 2  # the cache: one backbone pass per micro-batch, before any step
        backbone_before = {n: p.detach().clone() for n, p in model.backbone.named_parameters()}
        head_before = [p.detach().clone() for p in model.head.parameters()]
        step()
        step()
        assert len(calls) == encoded  # the steps themselves never call the backbone
        for n, p in model.backbone.named_parameters():
            assert p.grad is None, n
            torch.testing.assert_close(p.detach(), backbone_before[n])
        assert any(not torch.equal(p.detach(), q) for p, q in zip(model.head.parameters(), head_before))
        step_full = _step_fn(model, "as_configured", make_batches(2, 2), 1.0, 1e-3)
        step_full()
        assert len(calls) == encoded + 2  # the configured step runs it once per micro-batch
    finally:
        hook.remove()
        model.load_state_dict(state)
        model.zero_grad(set_to_none=True)


def test_the_training_optimizer_is_the_fused_adamw_with_the_same_update():
    """aqf.train.hf.adamw: torch's fused kernel for CPU/CUDA parameters, AdamW's update to rounding."""
    from aqf.train.hf import adamw

    g = torch.Generator().manual_seed(0)
    start = [torch.randn(5, 3, generator=g), torch.randn(7, generator=g)]
    grads = [[torch.randn(p.shape, generator=g) for p in start] for _ in range(3)]
    runs = []
    for make in (
        lambda ps: adamw([{"params": ps, "weight_decay": 0.1}], lr=1e-2),
        lambda ps: torch.optim.AdamW([{"params": ps, "weight_decay": 0.1}], lr=1e-2, foreach=False),
    ):
        ps = [p.clone().requires_grad_() for p in start]
        opt = make(ps)
        for step in grads:
            for p, gr in zip(ps, step):
                p.grad = gr.clone()
            opt.step()
        runs.append((opt, ps))
    (fused, a), (_, b) = runs
    assert fused.defaults["fused"] is True
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, atol=1e-6, rtol=1e-6)
