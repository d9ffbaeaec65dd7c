"""Small helpers around the Hugging Face ``Trainer`` shared by the training stages."""

from __future__ import annotations

import os
from pathlib import Path


def last_checkpoint(d: Path) -> Path | None:
    """The ``checkpoint-N`` folder with the largest N under ``d`` (None when there is none)."""
    if not d.is_dir():
        return None
    cks = sorted((p for p in d.glob("checkpoint-*") if p.name.split("-")[-1].isdigit()),
                 key=lambda p: int(p.name.split("-")[-1]))
    return cks[-1] if cks else None


def world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))
