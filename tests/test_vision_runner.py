"""The fixed-grid vision tower (:mod:`aqf.model.vision_runner`) against the tower's own forward."""

from __future__ import annotations

import pytest
import torch

from aqf.config import load_config
from aqf.model.backbone import build_tiny
from aqf.model.vision_runner import FixedGridVisionEncoder, SharedGridTower


@pytest.fixture(scope="module")
def visual():
    cfg = load_config("tiny")
    vis = build_tiny(cfg.backbone, 0).model.model.visual
    with torch.no_grad():  # away from the initialisation's symmetric values (unit norms, zero biases)
        g = torch.Generator().manual_seed(1)
        for p in vis.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return vis


@pytest.mark.parametrize("grid", [(1, 10, 10), (1, 8, 12), (2, 6, 4)])
def test_fixed_grid_encoder_gives_the_towers_tokens(visual, grid):
    """Square, ragged windows (8 x 12 patches: windows of 4x4, 4x2 merged tokens) and two temporal
    slices; window blocks and full-attention blocks both occur in the tiny tower."""
    assert 0 < len(visual.fullatt_block_indexes) < len(visual.blocks)
    t, h, w = grid
    row = visual.patch_embed.proj.weight[0].numel()
    pixels = torch.randn(t * h * w, row, generator=torch.Generator().manual_seed(2))
    thw = torch.tensor([grid])
    with torch.no_grad():
        want = visual(pixels, grid_thw=thw).pooler_output
        got = FixedGridVisionEncoder(visual, thw)(pixels)
    assert got.shape == want.shape == (t * h * w // 4, visual.merger.mlp[-1].out_features)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_fixed_grid_encoder_runs_the_towers_own_weights(visual):
    """Nothing is copied: a change of the tower's weights (training, loading) is what runs."""
    thw = torch.tensor([[1, 10, 10]])
    enc = FixedGridVisionEncoder(visual, thw)
    pixels = torch.randn(100, visual.patch_embed.proj.weight[0].numel(), generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        before = enc(pixels)
        w = visual.blocks[0].attn.qkv.weight
        saved = w.clone()
        w.mul_(1.5)
        try:
            after, want = enc(pixels), visual(pixels, grid_thw=thw).pooler_output
        finally:
            w.copy_(saved)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, want, atol=1e-5, rtol=1e-5)


def test_fixed_grid_encoder_takes_one_image_grid(visual):
    with pytest.raises(ValueError, match="grid of one image, got 2 rows"):
        FixedGridVisionEncoder(visual, torch.tensor([[1, 10, 10], [1, 10, 10]]))


def test_fixed_grid_encoder_takes_a_batch_of_frames_with_its_gradients(visual):
    """Training batches: N frames of one grid at once give the tower's tokens for the N frames and
    the same parameter gradients (to float rounding)."""
    thw = torch.tensor([[1, 8, 12]])
    n, row = 3, visual.patch_embed.proj.weight[0].numel()
    pixels = torch.randn(n * 96, row, generator=torch.Generator().manual_seed(4))
    weights = torch.randn(n * 24, visual.merger.mlp[-1].out_features, generator=torch.Generator().manual_seed(5))

    def tokens_and_grads(run):
        visual.zero_grad(set_to_none=True)
        tokens = run()
        (tokens * weights).sum().backward()
        grads = {k: p.grad.clone() for k, p in visual.named_parameters()}
        visual.zero_grad(set_to_none=True)
        return tokens.detach(), grads

    want, want_grads = tokens_and_grads(lambda: visual(pixels, grid_thw=thw.repeat(n, 1)).pooler_output)
    got, got_grads = tokens_and_grads(lambda: FixedGridVisionEncoder(visual, thw)(pixels))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert want_grads.keys() == got_grads.keys()
    for k in want_grads:
        torch.testing.assert_close(got_grads[k], want_grads[k], atol=1e-4, rtol=1e-4, msg=k)


def test_fixed_grid_encoder_rejects_pixels_that_are_not_whole_images(visual):
    enc = FixedGridVisionEncoder(visual, torch.tensor([[1, 10, 10]]))
    with pytest.raises(ValueError, match="not whole images of 100 patches"):
        enc(torch.zeros(150, visual.patch_embed.proj.weight[0].numel()))


def test_shared_grid_tower_keeps_one_encoder_per_grid_and_declines_mixed_grids(visual):
    shared = SharedGridTower(visual)
    a = shared.encoder_for(torch.tensor([[1, 10, 10]] * 4))
    assert isinstance(a, FixedGridVisionEncoder) and a.grid == (1, 10, 10)
    assert shared.encoder_for(torch.tensor([[1, 10, 10]])) is a
    assert shared.encoder_for(torch.tensor([[1, 8, 12]])) is not a
    assert shared.encoder_for(torch.tensor([[1, 10, 10], [1, 8, 12]])) is None
