"""The policy dataset's in-memory encode cache: a cached item equals a fresh encoding, the byte
budget is respected, and 0 turns it off."""

import pytest
import torch

from aqf.config import load_config
from aqf.data.generate import generate_split
from aqf.data.store import load_dataset_dir
from aqf.errors import ConfigError
from aqf.model.backbone import backbone_from_config
from aqf.model.policy_data import PolicyCollator, PolicyDataset, _item_bytes
from aqf.model.sequence import SequenceBuilder
from small import SMALL_DATA, SMALL_MODEL


@pytest.fixture(scope="module")
def table_and_builder(tmp_path_factory):
    out = tmp_path_factory.mktemp("policy_data") / "train"
    cfg = load_config("tiny", SMALL_DATA + SMALL_MODEL)
    generate_split("train", 2, out, cfg, workers=1, show_progress=False)
    table, _ = load_dataset_dir(out)
    bb = backbone_from_config(cfg.backbone, seed=0)
    return table, SequenceBuilder(bb.processor, cfg.backbone)


def _same(a: dict, b: dict) -> None:
    for k in ("input_ids", "labels", "mm_token_type_ids", "pixel_values", "image_grid_thw"):
        torch.testing.assert_close(getattr(a["encoded"], k), getattr(b["encoded"], k), rtol=0, atol=0)
    for k in ("actions", "mask", "progress"):
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert a["sample_id"] == b["sample_id"]


class _CountingTable:
    """A table that counts its row reads (a cache hit reads no row)."""

    def __init__(self, table):
        self.table, self.reads = table, 0

    def __len__(self):
        return len(self.table)

    def __getitem__(self, i):
        self.reads += 1
        return self.table[i]


def test_cached_items_equal_fresh_ones_and_the_budget_holds(table_and_builder):
    table, builder = table_and_builder
    assert len(table) >= 4
    fresh = PolicyDataset(table, builder)
    probe = PolicyDataset(table, builder, cache_mb=64)
    probe[0]
    per_row = _item_bytes(probe._cache[0])
    # the cache keeps the frame at the processor's size, not the float pixel values
    assert probe._cache[0]["encoded"].pixel_values is None
    pixel_bytes = fresh[0]["encoded"].pixel_values.numel() * 4
    assert per_row < pixel_bytes / 4
    budget_rows = 3
    counting = _CountingTable(table)
    cached = PolicyDataset(counting, builder, cache_mb=budget_rows * per_row / 2**20 * 1.01)
    for _ in range(2):  # the second pass reads the cache
        for i in range(len(table)):
            _same(cached[i], fresh[i])
    assert len(cached._cache) == budget_rows and cached._cached_bytes <= cached.cache_bytes
    reads = counting.reads
    _same(cached[0], fresh[0])
    assert counting.reads == reads  # served from memory: the row is not read again
    assert fresh[0] is not fresh[0] and not fresh._cache  # 0 MB: no cache
    # a cached item handed out and altered leaves the cache as it was
    cached[0]["encoded"].pixel_values.fill_(0)
    _same(cached[0], fresh[0])
    # collating cached items does not alter them (the batch is a copy)
    before = cached[0]["encoded"].input_ids.clone()
    batch = PolicyCollator(builder)([cached[0], cached[1]])
    batch["input_ids"].fill_(0)
    torch.testing.assert_close(cached[0]["encoded"].input_ids, before, rtol=0, atol=0)


def test_a_negative_cache_size_is_a_config_error():
    with pytest.raises(ConfigError, match="train.policy.encode_cache_mb must be >= 0, got -1"):
        load_config("tiny", ["train.policy.encode_cache_mb=-1"])
