"""Rows of a sample dataset as joint training examples: the instruction sequence (language labels
on the B_S..E_S span) plus the action chunk, its mask and the progress-to-go targets. The policy's
input processing, shared by training (:mod:`aqf.train.train_policy`) and the open-loop evaluation
(:mod:`aqf.eval.open_loop`)."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from aqf.data.store import DatasetFileError
from aqf.model.sequence import SequenceBuilder, frame_array

REQUIRED_COLUMNS = ("image", "task", "instruction", "actions", "mask", "progress", "episode_id")


def check_policy_table(table, where: str) -> None:
    """A dataset that lacks what joint training reads is an error naming the missing columns."""
    cols = set(table.column_names)
    missing = [c for c in REQUIRED_COLUMNS if c not in cols]
    if missing:
        raise DatasetFileError(
            f"dataset '{where}' lacks the column(s) {', '.join(missing)} that policy training "
            "reads (make it with `aqf data generate`)"
        )
    if len(table) == 0:
        raise DatasetFileError(f"dataset '{where}' has no rows")


def _item_bytes(item: dict) -> int:
    enc = item["encoded"]
    tensors = [v for v in vars(enc).values() if isinstance(v, torch.Tensor)]
    tensors += [item["actions"], item["mask"], item["progress"]]
    return sum(t.numel() * t.element_size() for t in tensors)


class PolicyDataset(Dataset):
    """Item i: ``{"encoded": Encoded, "actions": (H, 4), "mask": (H,), "progress": (H,), "sample_id": i}``.

    ``cache_mb`` > 0 keeps encoded items in memory up to that many MB (first come), so later epochs
    skip reading the row and running the image processor (about 8 ms a row on the 2-core CPU, a
    fifth of a tiny-preset step at 16 rows); encoding is deterministic, so a cached item equals a
    fresh one. Items beyond the budget are encoded on every access."""

    def __init__(self, table, builder: SequenceBuilder, id_offset: int = 0, cache_mb: float = 0.0) -> None:
        self.table, self.builder, self.id_offset = table, builder, int(id_offset)
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: dict[int, dict] = {}
        self._cached_bytes = 0

    def __len__(self) -> int:
        return len(self.table)

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        hit = self._cache.get(i)
        if hit is not None:
            return hit
        item = self._encode(i)
        if self.cache_bytes:
            size = _item_bytes(item)
            if self._cached_bytes + size <= self.cache_bytes:
                self._cache[i] = item
                self._cached_bytes += size
        return item

    def _encode(self, i: int) -> dict:
        row = self.table[i]
        actions = np.asarray(row["actions"], dtype=np.float32)
        if not np.isfinite(actions).all():
            raise DatasetFileError(f"row {i} (episode {row['episode_id']}) has non-finite actions")
        return {
            "encoded": self.builder.encode(frame_array(row["image"]), row["task"], row["instruction"]),
            "actions": torch.from_numpy(actions),
            "mask": torch.tensor(row["mask"], dtype=torch.bool),
            "progress": torch.tensor(row["progress"], dtype=torch.float32),
            "sample_id": self.id_offset + int(i),
        }


class PolicyCollator:
    """Pads a list of :class:`PolicyDataset` items into the keyword arguments of ``NavVLA.forward``."""

    def __init__(self, builder: SequenceBuilder) -> None:
        self.builder = builder

    def __call__(self, items: list[dict]) -> dict[str, torch.Tensor]:
        batch = self.builder.collate([it["encoded"] for it in items], "right")
        batch["actions"] = torch.stack([it["actions"] for it in items])
        batch["action_mask"] = torch.stack([it["mask"] for it in items])
        batch["progress"] = torch.stack([it["progress"] for it in items])
        batch["sample_ids"] = torch.tensor([it["sample_id"] for it in items], dtype=torch.long)
        return batch
