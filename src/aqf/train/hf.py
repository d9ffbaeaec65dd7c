"""Small helpers around the Hugging Face ``Trainer`` shared by the training stages."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def tensorboard_dir(path: str | Path) -> Iterator[None]:
    """Points the Trainer's TensorBoard callback at ``path`` for the duration of the block."""
    previous = os.environ.get("TENSORBOARD_LOGGING_DIR")
    os.environ["TENSORBOARD_LOGGING_DIR"] = str(path)
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("TENSORBOARD_LOGGING_DIR", None)
        else:
            os.environ["TENSORBOARD_LOGGING_DIR"] = previous


def last_checkpoint(d: Path) -> Path | None:
    """The ``checkpoint-N`` folder with the largest N under ``d`` (None when there is none)."""
    if not d.is_dir():
        return None
    cks = sorted((p for p in d.glob("checkpoint-*") if p.name.split("-")[-1].isdigit()),
                 key=lambda p: int(p.name.split("-")[-1]))
    return cks[-1] if cks else None


def world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))
