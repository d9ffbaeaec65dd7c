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


def whole_run_loss(log_history: list[dict], fallback: float) -> float:
    """The mean training loss over the whole run, resumed parts included: the mean of the logged
    per-interval losses (the Trainer's own ``training_loss`` covers only the current session, so after
    a resume it would describe the resumed part alone). ``fallback`` when nothing was logged."""
    losses = [float(h["loss"]) for h in log_history if "loss" in h]
    return sum(losses) / len(losses) if losses else float(fallback)

