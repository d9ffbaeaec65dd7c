"""The action-facing interfaces: shapes, the Action QFormer layer's query slice and visual source,
and each ablation switch."""

import math

import pytest
import torch

from aqf.model.interfaces import ABLATIONS, ActionQFormer, ActionQFormerConfig, DirectFusion, DirectFusionConfig
from aqf.model.interfaces.modeling_interfaces import InputProjection
from aqf.model.parse_pack import ParsePack

D = 32


def fake_pack(B=2, n_img=6, n_ins=(4, 2), seed=0) -> ParsePack:
    g = torch.Generator().manual_seed(seed)
    img = torch.randn(B, n_img, D, generator=g)
    lat = torch.randn(B, n_img, D, generator=g)
    n = max(n_ins)
    ins = torch.randn(B, n, D, generator=g)
    ins_mask = torch.zeros(B, n, dtype=torch.bool)
    for b, k in enumerate(n_ins):
        ins_mask[b, :k] = True
        ins[b, k:] = 0
    return ParsePack(
        img,
        lat,
        torch.ones(B, n_img, dtype=torch.bool),
        ins,
        ins_mask,
        torch.ones(B, dtype=torch.bool),
        torch.ones(B, dtype=torch.bool),
        image_grid=torch.tensor([[1, n_img]] * B),  # one row of n_img merged tokens
    )


def shifted(x: torch.Tensor, seed: int = 1) -> torch.Tensor:
    """``x`` plus unit noise: a change the input LayerNorms cannot undo (a scaled copy they would)."""
    return x + torch.randn(x.shape, generator=torch.Generator().manual_seed(seed))


def aqf(**kw) -> ActionQFormer:
    torch.manual_seed(0)
    return ActionQFormer(
        ActionQFormerConfig(
            d_model=16,
            num_heads=2,
            num_queries=kw.pop("num_queries", 5),
            num_layers=kw.pop("num_layers", 2),
            ffn_mult=2,
            **kw,
        ),
        D,
        D,
    ).eval()


def test_shapes_of_both_interfaces():
    pack = fake_pack()
    out = aqf()(pack, need_weights=True)
    assert out.z.shape == (2, 16) and out.tokens.shape == (2, 5, 16)
    assert out.cross_attention.shape == (2, 2, 5, 6)  # (B, K, M, N_I)
    torch.testing.assert_close(out.cross_attention.sum(-1), torch.ones(2, 2, 5))
    df = DirectFusion(DirectFusionConfig(d_model=16, num_heads=2, num_layers=1, ffn_mult=2), D, D).eval()
    o = df(pack)
    assert o.z.shape == (2, 16) and o.tokens.shape == (2, 6 + 4, 16)


def test_padding_of_the_instruction_does_not_change_the_output():
    pack = fake_pack(n_ins=(4, 2))
    m = aqf()
    z = m(pack).z
    padded = fake_pack(n_ins=(4, 2))
    padded.instruction[1, 2:] = 123.0  # garbage in padded slots
    torch.testing.assert_close(m(padded).z, z)
    df = DirectFusion(DirectFusionConfig(d_model=16, num_heads=2, num_layers=2, ffn_mult=2), D, D).eval()
    torch.testing.assert_close(df(padded).z, df(pack).z)


def test_qformer_layer_keeps_only_the_query_slice_and_reads_the_original_instruction():
    m = aqf(num_layers=2)
    pack = fake_pack()
    seen = []
    for layer in m.layers:
        layer.self_attn.register_forward_hook(lambda mod, args, kwargs, out: seen.append(out[0]), with_kwargs=True)
    out = m(pack)
    ins = m.instruction_in(pack.instruction)
    M = m.cfg.num_queries
    assert out.tokens.shape[1] == M
    for x in seen:  # self-attention output is [Q; H_S] ...
        assert x.shape[1] == M + pack.instruction.shape[1]
    # ... and the second layer's self-attention saw the *projected inherited* H_S, not an updated one
    captured = []
    h = m.layers[1].self_attn.register_forward_hook(
        lambda mod, args, kwargs, out: captured.append(args[0]), with_kwargs=True
    )
    m(pack)
    h.remove()
    torch.testing.assert_close(captured[0][:, M:], ins)


@pytest.mark.parametrize("source", ["vision_encoder", "image_latent"])
def test_cross_attention_keys_are_the_chosen_visual_source(source):
    m = aqf(visual_source=source)
    pack = fake_pack()
    keys = []
    m.layers[0].cross_attn.attn.register_forward_hook(
        lambda mod, args, kwargs, out: keys.append(args[1]), with_kwargs=True
    )
    z = m(pack).z
    want = m.layers[0].cross_attn.norm_kv(InputProjection.forward(m.image_in, pack.image(source)))
    torch.testing.assert_close(keys[0], want)
    other = fake_pack()
    if source == "vision_encoder":
        other.image_latent = other.image_latent + 5.0  # the unused source does not matter
    else:
        other.image_tokens = other.image_tokens + 5.0
    torch.testing.assert_close(m(other).z, z)


def test_query_only_readout_ignores_the_instruction_representation():
    q = torch.randn(2, 5, 16)
    a, b = torch.randn(2, 16), torch.randn(2, 16)
    qo = aqf(query_only=True)
    torch.testing.assert_close(qo.combine(q, a), qo.combine(q, b))  # fixed queries -> independent of H_S
    full = aqf()
    assert not torch.allclose(full.combine(q, a), full.combine(q, b))
    assert qo.readout.in_features == 16 and full.readout.in_features == 32


def test_each_ablation_changes_what_it_should():
    """Each named ablation, applied as the overrides ``aqf reproduce --full`` uses, against the full
    Action QFormer of the same preset."""
    from aqf.config import load_config

    small = ["policy.action_qformer.d_model=16", "policy.action_qformer.num_heads=2"]

    def built(name: str | None) -> ActionQFormer:
        cfg = load_config("tiny", small + list(ABLATIONS.get(name, ())))
        torch.manual_seed(0)
        return ActionQFormer(cfg.policy.action_qformer, D, D).eval()

    assert set(ABLATIONS) == {"image_latent", "query_only", "reduced_depth", "reduced_queries"}
    full = built(None)
    pack = fake_pack()
    assert (len(full.layers), full.queries.shape[0], full.readout.in_features) == (4, 16, 32)

    assert len(built("reduced_depth").layers) == 2
    reduced_q = built("reduced_queries")
    assert reduced_q.queries.shape[0] == 8 and reduced_q(pack).tokens.shape == (2, 8, 16)
    assert built("query_only").readout.in_features == 16  # z from the pooled queries alone

    latent = built("image_latent")
    with torch.no_grad():
        base = latent(pack).z
    p_tokens, p_latent = fake_pack(), fake_pack()
    p_tokens.image_tokens = shifted(p_tokens.image_tokens)  # what the full model reads
    p_latent.image_latent = shifted(p_latent.image_latent)  # what the ablation reads
    with torch.no_grad():
        assert torch.equal(latent(p_tokens).z, base) and not torch.allclose(latent(p_latent).z, base)
        assert not torch.allclose(full(p_tokens).z, full(pack).z) and torch.equal(full(p_latent).z, full(pack).z)


def test_direct_fusion_uses_image_and_instruction():
    """By default direct fusion reads the image latent (the methodology's H_I), not the encoder's tokens."""
    assert (
        DirectFusionConfig().visual_source == "image_latent" and ActionQFormerConfig().visual_source == "vision_encoder"
    )
    for source, part in (("image_latent", "image_latent"), ("vision_encoder", "image_tokens")):
        cfg = DirectFusionConfig(d_model=16, num_heads=2, num_layers=1, ffn_mult=2, visual_source=source)
        df = DirectFusion(cfg, D, D).eval()
        pack = fake_pack()
        z = df(pack).z
        p2 = fake_pack()
        p2.instruction = shifted(p2.instruction) * p2.instruction_mask.unsqueeze(-1)
        p3, p4 = fake_pack(), fake_pack()
        setattr(p3, part, shifted(getattr(p3, part)))
        other = "image_tokens" if part == "image_latent" else "image_latent"
        setattr(p4, other, shifted(getattr(p4, other)))  # the source it does not read
        assert not torch.allclose(df(p2).z, z) and not torch.allclose(df(p3).z, z)
        assert torch.equal(df(p4).z, z)


def test_bad_interface_settings_are_refused():
    from aqf.errors import ConfigError

    with pytest.raises(ConfigError, match="visual_source"):
        ActionQFormerConfig(visual_source="pixels")
    with pytest.raises(ConfigError, match="divisible"):
        ActionQFormerConfig(d_model=30, num_heads=4)
    with pytest.raises(ConfigError, match="num_queries"):
        ActionQFormerConfig(num_queries=0)


# --------------------------------------------------------------------------- image position encoding
def _with_grid(pack: ParsePack, rows: int, cols: int) -> ParsePack:
    pack.image_grid = torch.tensor([[rows, cols]] * len(pack.image_tokens))
    return pack


def test_grid_sincos_features_place_each_token_row_major_and_zero_the_padding():
    from aqf.model.interfaces.layers import grid_sincos_features

    grid = torch.tensor([[2, 3], [1, 2]])  # 6 tokens and 2 tokens (the rest padding)
    f = grid_sincos_features(grid, 6, num_frequencies=1)  # (B, N, 4): sin r, cos r, sin c, cos c
    assert f.shape == (2, 6, 4)
    k = 4  # row 1, column 1 of a 2 x 3 grid: centre (0.75, 0.5)
    want = torch.tensor([math.sin(math.pi * 0.75), math.cos(math.pi * 0.75), 1.0, 0.0])
    torch.testing.assert_close(f[0, k], want, atol=1e-6, rtol=0)
    assert torch.equal(f[1, 2:], torch.zeros(4, 4))
    # the two columns of the 1 x 2 grid differ only in the column features
    torch.testing.assert_close(f[1, 0, :2], f[1, 1, :2])
    assert not torch.allclose(f[1, 0, 2:], f[1, 1, 2:])


@pytest.mark.parametrize("interface", ["direct_fusion", "action_qformer"])
def test_without_a_position_encoding_the_interfaces_cannot_tell_left_from_right(interface):
    """Why ``image_position`` exists: both interfaces are invariant to the order of the image
    tokens, so mirroring the frame's columns leaves z unchanged unless positions are encoded."""

    def build(position: str):
        torch.manual_seed(0)
        if interface == "direct_fusion":
            cfg = DirectFusionConfig(d_model=16, num_heads=2, num_layers=1, ffn_mult=2, image_position=position)
            return DirectFusion(cfg, D, D).eval()
        return aqf(image_position=position)

    pack = _with_grid(fake_pack(n_img=6), 2, 3)
    mirrored = _with_grid(fake_pack(n_img=6), 2, 3)
    order = torch.tensor([2, 1, 0, 5, 4, 3])  # each row's columns reversed
    mirrored.image_tokens = pack.image_tokens[:, order]
    mirrored.image_latent = pack.image_latent[:, order]
    plain, placed = build("none"), build("sincos_2d")
    torch.testing.assert_close(plain(mirrored).z, plain(pack).z)
    assert (placed(mirrored).z - placed(pack).z).abs().max() > 1e-3


def test_a_position_encoding_needs_the_pack_grid_and_keeps_the_checkpoint_keys():
    from aqf.errors import AQFError

    m = aqf(image_position="sincos_2d")
    no_grid = fake_pack()
    no_grid.image_grid = None
    with pytest.raises(AQFError, match="image_grid"):
        m(no_grid)
    assert m(_with_grid(fake_pack(), 2, 3)).z.shape == (2, 16)
    plain_keys = {k for k in aqf().state_dict() if k.startswith("image_in.")}
    assert plain_keys == {"image_in.norm.weight", "image_in.norm.bias", "image_in.proj.weight", "image_in.proj.bias"}
    extra = {k for k in m.state_dict() if k.startswith("image_in.")} - plain_keys
    assert extra == {"image_in.position.proj.weight", "image_in.position.proj.bias"}


def test_image_position_is_validated():
    from aqf.errors import ConfigError

    with pytest.raises(ConfigError, match="image_position 'learned'"):
        ActionQFormerConfig(image_position="learned")
    with pytest.raises(ConfigError, match="image_position_frequencies"):
        DirectFusionConfig(image_position="sincos_2d", image_position_frequencies=0)
