"""The joint model: gradient routing decides exactly which parameter groups L_action reaches, the
r = 0 / r = 1 special cases skip the other branch, and the interpolation in between."""

import numpy as np
import pytest
import torch

from aqf.errors import AQFError, ConfigError
from aqf.model.backbone import build_tiny
from aqf.model.configuration_backbone import BackboneConfig
from aqf.model.configuration_vla import PolicyConfig
from aqf.model.interfaces import ActionQFormerConfig, DirectFusionConfig
from aqf.model.modeling_vla import NavVLA
from aqf.model.policy import DiffusionHeadConfig
from aqf.model.routing import ROUTINGS, GradientRouting
from aqf.model.sequence import SequenceBuilder

CFG = BackboneConfig(min_pixels=3136, max_pixels=3136)
HEAD = DiffusionHeadConfig(cond_dim=32, down_dims=(16, 32), step_embed_dim=16, train_timesteps=20, inference_steps=3)
ALL = {"vision_encoder", "language_backbone", "interface", "head"}
# Which groups L_action reaches under each setting (default visual source: the vision encoder's tokens).
EXPECTED = {
    "action_update_blocked": {"interface", "head"},
    "lang_backbone_blocked": {"vision_encoder", "interface", "head"},
    "vision_encoder_frozen": {"language_backbone", "interface", "head"},
    "full_update": ALL,
    "block_image_route": ALL,  # H_S carries it into the LM and, through it, the vision tower
    "block_instruction_route": {"vision_encoder", "interface", "head"},
}


@pytest.fixture(scope="module")
def bb():
    return build_tiny(CFG, seed=0)


def policy_cfg(interface="action_qformer", **aqf):
    return PolicyConfig(
        interface=interface,
        action_qformer=ActionQFormerConfig(d_model=32, num_heads=2, num_queries=4, num_layers=2, ffn_mult=2, **aqf),
        direct_fusion=DirectFusionConfig(
            d_model=32, num_heads=2, num_layers=1, ffn_mult=2, visual_source=aqf.get("visual_source", "vision_encoder")
        ),
        head=HEAD,
    )


def make_batch(bb, n=2):
    b = SequenceBuilder(bb.processor, CFG)
    rng = np.random.default_rng(0)
    items = [
        b.encode(rng.integers(0, 255, (56, 56, 3), dtype=np.uint8), "find the fridge", instr)
        for instr in ("turn left", "move towards the red sofa")[:n]
    ]
    batch = b.collate(items)
    batch["actions"] = torch.tensor(rng.normal(size=(n, 8, 4)) * 0.3, dtype=torch.float32)
    batch["action_mask"] = torch.ones(n, 8, dtype=torch.bool)
    batch["action_mask"][1, 5:] = False
    batch["progress"] = torch.rand(n, 8)
    batch["sample_ids"] = torch.arange(n)
    return batch


def fresh(bb, routing, interface="action_qformer", **aqf):
    import copy

    from aqf.model.backbone import Backbone

    clone = Backbone(copy.deepcopy(bb.model), bb.processor, bb.path)
    torch.manual_seed(0)
    return NavVLA(clone, policy_cfg(interface, **aqf), routing, CFG)


def groups_with_gradient(model) -> set[str]:
    hit = set()
    for g, params in model.parameter_groups().items():
        if any(p.grad is not None and float(p.grad.abs().sum()) > 0 for _, p in params):
            hit.add(g)
    return hit


@pytest.mark.parametrize("interface", ["action_qformer", "direct_fusion"])
@pytest.mark.parametrize("routing", ROUTINGS)
def test_action_loss_reaches_exactly_the_groups_the_routing_allows(bb, routing, interface):
    model = fresh(bb, routing, interface)
    model.r_loss_weight = 0.0  # L_action alone
    out = model(**make_batch(bb))
    out.loss.backward()
    assert groups_with_gradient(model) == EXPECTED[routing]
    frozen = [n for n, p in model.parameter_groups()["vision_encoder"] if p.requires_grad]
    assert (not frozen) == (routing == "vision_encoder_frozen")


def test_image_latent_source_routes_through_the_language_model(bb):
    model = fresh(bb, "block_instruction_route", visual_source="image_latent")
    model.r_loss_weight = 0.0
    model(**make_batch(bb)).loss.backward()
    assert groups_with_gradient(model) == ALL  # H_I now comes from the LM's hidden states
    model = fresh(bb, "lang_backbone_blocked", visual_source="image_latent")
    model.r_loss_weight = 0.0
    model(**make_batch(bb)).loss.backward()
    assert groups_with_gradient(model) == {"interface", "head"}


def test_the_image_latent_comes_from_its_own_layer_and_carries_the_action_gradient_into_the_lm(bb):
    """backbone.image_latent_layer = -1 beside hidden_layer = 0: direct fusion's image side reads the
    last layer's states at the image positions, so L_action reaches the language model through it
    even when the instruction route is blocked (at layer 0 it would reach only the tower)."""
    import copy
    from dataclasses import replace

    from aqf.model.backbone import Backbone

    def model_at(image_layer, routing="block_instruction_route"):
        clone = Backbone(copy.deepcopy(bb.model), bb.processor, bb.path)
        torch.manual_seed(0)
        cfg = replace(CFG, hidden_layer=0, image_latent_layer=image_layer)
        return NavVLA(clone, policy_cfg("direct_fusion", visual_source="image_latent"), routing, cfg)

    batch = make_batch(bb)
    for layer in (-1, None):
        model = model_at(layer)
        model.r_loss_weight = 0.0
        out = model(**batch)
        states = model.backbone(
            **{
                k: batch[k]
                for k in ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids")
            },
            output_hidden_states=True,
        ).hidden_states
        pos = out.pack.image_positions[0]
        want = states[-1 if layer == -1 else 0][0, pos]
        torch.testing.assert_close(out.pack.image_latent[0, : len(pos)], want, atol=1e-5, rtol=1e-5)
        out.loss.backward()
        # at layer 0 the states at the image positions are the tower's tokens: the LM is bypassed
        assert groups_with_gradient(model) == (ALL if layer == -1 else {"vision_encoder", "interface", "head"})
    with pytest.raises(AQFError, match="backbone.image_latent_layer = 9 does not exist"):
        model_at(9)


def test_language_loss_still_trains_the_backbone_when_the_action_route_is_blocked(bb):
    model = fresh(bb, "action_update_blocked")
    model.r_loss_weight = 1.0
    model(**make_batch(bb)).loss.backward()
    assert groups_with_gradient(model) == {"vision_encoder", "language_backbone"}


def test_r_one_never_runs_the_action_branch_and_r_zero_never_the_language_loss(bb):
    model = fresh(bb, "full_update")
    calls = {"action": 0, "lang": 0}
    act, lang = model.action_branch, model.compute_language_loss

    def count_action(*a, **k):
        calls["action"] += 1
        return act(*a, **k)

    def count_lang(*a, **k):
        calls["lang"] += 1
        return lang(*a, **k)

    model.action_branch, model.compute_language_loss = count_action, count_lang
    batch = make_batch(bb)
    model.r_loss_weight = 1.0
    out1 = model(**batch)
    assert calls == {"action": 0, "lang": 1} and out1.head is None and out1.action_loss is None
    model.r_loss_weight = 0.0
    out0 = model(**batch)
    assert calls == {"action": 1, "lang": 1} and out0.lang is None
    model.r_loss_weight = 0.25
    out = model(**batch)
    assert calls == {"action": 2, "lang": 2}
    torch.testing.assert_close(out.loss, 0.75 * out0.loss + 0.25 * out1.loss)  # same noise: seeded per sample
    torch.testing.assert_close(out0.loss, out0.action_loss)


def test_language_loss_includes_format_and_margin_terms(bb):
    from aqf.model.losses import LanguageLossWeights

    model = fresh(bb, "full_update")
    model.r_loss_weight = 1.0
    batch = make_batch(bb)
    plain = model(**batch).loss
    model.lang_weights = LanguageLossWeights(format_weight=0.5, start_weight=2.0, margin_weight=0.3, margin=1.0)
    out = model(**batch)
    torch.testing.assert_close(out.loss, out.lang.token + 0.5 * out.lang.format + 0.3 * out.lang.margin)
    assert float(out.loss.detach()) > float(plain.detach())


def test_noise_is_seeded_per_sample_and_step(bb):
    model = fresh(bb, "full_update")
    n1, t1 = model.noise_for(torch.tensor([3, 4]), 2, "cpu")
    n2, t2 = model.noise_for(torch.tensor([4]), 1, "cpu")
    torch.testing.assert_close(n1[1:], n2)
    model.noise_step = 1
    n3, _ = model.noise_for(torch.tensor([4]), 1, "cpu")
    assert not torch.allclose(n3, n2)


def test_sampled_actions_are_metres_with_unit_headings(bb):
    model = fresh(bb, "full_update").eval()
    batch = make_batch(bb)
    pack = model.encode(batch)
    s = model.sample_actions(pack, 3, torch.Generator().manual_seed(0))
    assert s.shape == (2, 3, 8, 4)
    torch.testing.assert_close(s[..., 2:].norm(dim=-1), torch.ones(2, 3, 8))


def test_bad_routing_and_r_are_refused(bb):
    with pytest.raises(ConfigError, match="unknown gradient routing 'half'"):
        GradientRouting.from_name("half")
    model = fresh(bb, "full_update")
    model.r_loss_weight = 1.5
    with pytest.raises(AQFError, match=r"r_loss_weight must be in \[0, 1\]"):
        model(**make_batch(bb))


def test_several_noise_draws_average_the_single_draw_losses(bb):
    import copy

    model = fresh(bb, "full_update")
    model.r_loss_weight = 0.0
    batch = make_batch(bb)
    three = copy.deepcopy(model.cfg)
    three.head.noise_draws = 3
    model.cfg = three
    noise, steps = model.noise_for(batch["sample_ids"], 2, "cpu")
    assert noise.shape == (6, 8, 4) and steps.shape == (6,)
    out = model(**batch)
    # the same loss by hand: each row repeated 3 times against its own 3 draws
    from aqf.model.policy import masked_mse

    pack = out.pack
    z = model.interface(pack).z.repeat_interleave(3, 0)
    a = model.normalizer.normalize(batch["actions"]).repeat_interleave(3, 0)
    m = batch["action_mask"].repeat_interleave(3, 0)
    eps = model.head.denoiser(model.head.train_scheduler.add_noise(a, noise, steps), steps, model.head.projector(z))
    torch.testing.assert_close(out.loss, masked_mse(eps, noise, m))


@pytest.mark.parametrize("interface", ["action_qformer", "direct_fusion"])
def test_the_batched_fixed_grid_tower_trains_as_the_towers_own_forward(bb, interface):
    """backbone.vision_runner: the batch's frames through one fixed-grid graph give the same loss and
    the same gradients in every parameter group as the tower's own forward, and the same pack."""
    import dataclasses

    batch = make_batch(bb)
    runs = {}
    for runner in ("tower", "fixed_grid"):
        model = fresh(bb, "full_update", interface)
        model.backbone_cfg = dataclasses.replace(CFG, vision_runner=runner)
        assert (model.shared_grid_encoder(batch["image_grid_thw"], "cpu") is None) == (runner == "tower")
        out = model(**batch)
        out.loss.backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        runs[runner] = (out.loss.detach(), out.pack.image_tokens, grads, model.encode(batch).image_tokens)
    (loss_t, img_t, g_t, enc_t), (loss_f, img_f, g_f, enc_f) = runs["tower"], runs["fixed_grid"]
    torch.testing.assert_close(loss_f, loss_t, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(img_f, img_t, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(enc_f, enc_t, atol=1e-5, rtol=1e-5)
    assert g_f.keys() == g_t.keys() and any(n.startswith("backbone.model.visual") for n in g_f)
    for n in g_t:
        torch.testing.assert_close(g_f[n], g_t[n], atol=1e-4, rtol=1e-3, msg=n)


def test_compiling_for_training_patches_the_step_modules_and_restores_them(bb):
    from aqf.model.compiled import compile_for_training

    model = fresh(bb, "full_update")
    lm = model.backbone.model.language_model
    names, restore = compile_for_training(model)
    assert names == ["language model", "interface", "denoiser", "fixed-grid vision tower"]
    assert all("forward" in vars(m) for m in (lm, model.interface, model.head.denoiser))
    assert model.shared_grid_tower.prepare is not None
    restore()
    assert not any("forward" in vars(m) for m in (lm, model.interface, model.head.denoiser))
    assert model.shared_grid_tower.prepare is None
    assert set(model.state_dict()) == set(fresh(bb, "full_update").state_dict())  # checkpoints unchanged
    # an encoder built before the call is compiled too; restore gives back the forward before it
    encoder = model.shared_grid_encoder(make_batch(bb)["image_grid_thw"], "cpu")
    assert encoder is not None and model.shared_grid_tower.encoders() == [encoder]
    marker = model.interface.forward
    model.interface.forward = marker
    names, restore = compile_for_training(model)
    assert "forward" in vars(encoder) and model.interface.forward is not marker
    restore()
    assert "forward" not in vars(encoder) and model.interface.forward is marker
    del model.interface.forward


def test_compiling_some_parts_runs_the_others_eager_and_refuses_unknown_parts(bb):
    """train.policy.compile_parts: exactly the named parts get a compiled forward, the others run
    their class's forward - even one a configured compile had patched - until restore; an
    unknown, repeated or empty list of parts is refused with the setting's name."""
    from aqf.errors import ConfigError
    from aqf.model.compiled import compile_for_training

    model = fresh(bb, "full_update")
    lm = model.backbone.model.language_model
    encoder = model.shared_grid_encoder(make_batch(bb)["image_grid_thw"], "cpu")
    marker = model.interface.forward
    model.interface.forward = marker  # as a configured compile leaves it
    names, restore = compile_for_training(model, ["vision_tower", "language_model"])
    assert names == ["language model", "fixed-grid vision tower"]  # in COMPILE_PARTS order
    assert "forward" in vars(lm) and "forward" in vars(encoder)
    assert "forward" not in vars(model.interface) and "forward" not in vars(model.head.denoiser)
    restore()
    assert model.interface.forward is marker and "forward" not in vars(lm) and "forward" not in vars(encoder)
    del model.interface.forward
    names, restore = compile_for_training(model, ["denoiser"])
    assert names == ["denoiser"] and model.shared_grid_tower.prepare is None  # new encoders: eager
    restore()
    for bad, why in (
        ([], "is empty"),
        (["lm"], "has unknown part 'lm'"),
        (["denoiser", "denoiser"], "names a part twice"),
    ):
        with pytest.raises(ConfigError, match=f"train.policy.compile_parts {why}"):
            compile_for_training(model, bad)
    assert not any("forward" in vars(m) for m in (lm, model.interface, model.head.denoiser, encoder))


def test_a_failed_compilation_warns_once_and_trains_eager(bb, monkeypatch):
    """No C++ compiler (simulated): every compiled part falls back to its own forward, with one
    warning each, and the step's loss and gradients are the eager ones."""
    from aqf.model.compiled import compile_for_training

    batch = make_batch(bb)
    eager = fresh(bb, "full_update")
    want = eager(**batch).loss
    model = fresh(bb, "full_update")
    monkeypatch.setattr(
        torch, "compile", lambda fn, **_: lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no C++ compiler"))
    )
    compile_for_training(model)
    with pytest.warns(RuntimeWarning, match=r"torch.compile of the .* failed \(RuntimeError: no C\+\+ compiler\)"):
        got = model(**batch).loss
    torch.testing.assert_close(got, want)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning: the parts run eager from now on
        model(**batch).loss.backward()
    assert not any("forward" in vars(m) for m in (model.interface, model.head.denoiser))


@pytest.mark.slow  # compiles the tiny model twice: 6 min on 2 busy cores
def test_a_compiled_step_differentiated_twice_trains_inside_gradients_taken_twice(bb):
    """The policy trainer's gradient-norm probe takes ``autograd.grad(retain_graph=True)`` of the
    action loss w.r.t. the backbone before ``backward()``. With AOT autograd's donated buffers (its
    default) the compiled step refuses that; inside ``gradients_taken_twice(True)`` (what
    ``aqf train policy`` enters with ``train.policy.compile`` and ``grad_norm_every``) both run and
    give the eager gradients."""
    from aqf.model.compiled import compile_for_training, gradients_taken_twice

    batch = make_batch(bb)

    def step(model):
        out = model(**batch)
        backbone = [p for _, p in model.parameter_groups()["language_backbone"]]
        probe = torch.autograd.grad(out.action_loss, backbone, retain_graph=True, allow_unused=True)
        out.loss.backward()
        grads = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
        return [g for g in probe if g is not None], grads

    want_probe, want_grads = step(fresh(bb, "full_update"))
    assert want_probe  # the action loss reaches the language model under full_update
    model = fresh(bb, "full_update")
    _, restore = compile_for_training(model)
    try:
        with gradients_taken_twice(True):
            probe, grads = step(model)
        donating = fresh(bb, "full_update")
        _, restore_donating = compile_for_training(donating)
        with gradients_taken_twice(False), pytest.raises(RuntimeError, match="donated buffers"):
            step(donating)
        restore_donating()
    finally:
        restore()
        torch._dynamo.reset()
    for got, want in zip(probe, want_probe):
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-3)
    assert grads.keys() == want_grads.keys()
    for n in grads:
        torch.testing.assert_close(grads[n], want_grads[n], atol=1e-4, rtol=1e-3, msg=n)
