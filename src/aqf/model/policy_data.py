"""Rows of a sample dataset as joint training examples: the instruction sequence (language labels
on the B_S..E_S span) plus the action chunk, its mask and the progress-to-go targets. The policy's
input processing, shared by training (:mod:`aqf.train.train_policy`) and the open-loop evaluation
(:mod:`aqf.eval.open_loop`)."""

from __future__ import annotations

import dataclasses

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
    return sum(t.numel() * t.element_size() for t in tensors) + item["frame"].nbytes


class PolicyDataset(Dataset):
    """Item i: ``{"encoded": Encoded, "actions": (H, 4), "mask": (H,), "progress": (H,), "sample_id": i}``.

    ``cache_mb`` > 0 keeps encoded items in memory up to that many MB (first come), so later epochs
    skip reading the row, decoding its PNG and resizing it (about 10 ms a row on the 2-core CPU, 0.17 s
    of a 16-row study step); encoding is deterministic, so a cached item equals a fresh one. A cached
    item keeps the frame at the processor's size (uint8, 59 KB at 140 x 140) instead of its float
    pixel values (470 KB, 3 channels x 2 temporal copies x 4 bytes), which are expanded again at each
    access (well under a millisecond): the study's 10,868 training rows fit in 0.7 GB, where their
    pixel values would take 5.1 GB and 2 GB held 4,360 of them. Items beyond the budget are encoded
    on every access."""

    def __init__(self, table, builder: SequenceBuilder, id_offset: int = 0, cache_mb: float = 0.0) -> None:
        self.table, self.builder, self.id_offset = table, builder, int(id_offset)
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: dict[int, dict] = {}
        self._cached_bytes = 0

    def __len__(self) -> int:
        return len(self.table)

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        cached = self._cache.get(i)
        if cached is None:
            item = self._encode(i)
            frame = item.pop("frame")
            if self.cache_bytes:
                compact = {**item, "frame": frame, "encoded": dataclasses.replace(item["encoded"], pixel_values=None)}
                size = _item_bytes(compact)
                if self._cached_bytes + size <= self.cache_bytes:
                    self._cache[i] = compact
                    self._cached_bytes += size
            return item
        item = {k: v for k, v in cached.items() if k != "frame"}
        item["encoded"] = dataclasses.replace(
            cached["encoded"], pixel_values=self.builder.pixel_values(cached["frame"])
        )
        return item

    def _encode(self, i: int) -> dict:
        row = self.table[i]
        actions = np.asarray(row["actions"], dtype=np.float32)
        if not np.isfinite(actions).all():
            raise DatasetFileError(f"row {i} (episode {row['episode_id']}) has non-finite actions")
        image = frame_array(row["image"])
        frame = self.builder.processor_frame(image)
        return {
            "frame": frame,
            "encoded": self.builder.encode(image, row["task"], row["instruction"], frame=frame),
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
