"""Per-frame features of a frozen vision tower: what the tower itself computes, once per frame."""

import pytest
import torch

from aqf.config import load_config
from aqf.model.backbone import backbone_from_config
from aqf.model.frozen_tower import FrozenTowerFeatures


@pytest.fixture(scope="module")
def tower():
    bb = backbone_from_config(load_config("tiny", []).backbone, seed=0)
    visual = bb.model.model.visual.eval()
    for p in visual.parameters():
        p.requires_grad_(False)
    return visual


def _frames(seed: int = 0):
    """(P, D) patches of 4 frames on a 10 x 10 patch grid (3 distinct: the first and third are one)."""
    g = torch.Generator().manual_seed(seed)
    a, b, c = (torch.randn(100, 1176, generator=g) for _ in range(3))
    return torch.cat([a, b, a, c]), torch.tensor([[1, 10, 10]] * 4)


def test_features_equal_the_towers_own_per_frame_output(tower):
    pv, grid = _frames()
    feats = FrozenTowerFeatures(tower)
    got = feats(pv, grid)
    assert len(got) == 4 and all(f.shape == (25, tower.config.out_hidden_size) for f in got)
    with torch.no_grad():
        alone = [tower(p, grid_thw=g[None]).pooler_output for p, g in zip(torch.split(pv, 100), grid)]
        batched = torch.split(tower(pv, grid_thw=grid).pooler_output, 25)
    for f, a, b in zip(got, alone, batched):
        assert torch.equal(f, a)  # each frame alone, so its batch-mates do not matter
        torch.testing.assert_close(f, b, rtol=1e-5, atol=1e-5)  # what the model's own forward gives
    assert torch.equal(got[0], got[2]) and not torch.equal(got[0], got[1])
    assert feats.stats() | {"mb": 0} == {"frames": 3, "hits": 1, "misses": 3, "mb": 0}
    again = feats(pv, grid)
    assert all(torch.equal(a, b) for a, b in zip(again, got)) and feats.stats()["hits"] == 5


def test_a_full_cache_still_computes_every_frame(tower):
    pv, grid = _frames(seed=1)
    feats = FrozenTowerFeatures(tower, max_mb=0.0)
    ref = FrozenTowerFeatures(tower)(pv, grid)
    assert all(torch.equal(a, b) for a, b in zip(feats(pv, grid), ref))
    assert feats.stats() == {"frames": 0, "hits": 0, "misses": 4, "mb": 0.0}


def test_bad_input_is_refused(tower):
    pv, grid = _frames()
    with pytest.raises(ValueError, match="patches"):
        FrozenTowerFeatures(tower)(pv[:-1], grid)
    trainable = backbone_from_config(load_config("tiny", []).backbone, seed=0).model.model.visual
    with pytest.raises(ValueError, match="frozen tower"):
        FrozenTowerFeatures(trainable)
