"""Small helpers around the Hugging Face ``Trainer`` shared by the training stages."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

log = logging.getLogger(__name__)


def checkpoint_is_complete(ck: Path) -> bool:
    """The Trainer writes ``trainer_state.json`` after the weights, optimizer and RNG states, so a
    checkpoint whose state file is missing or unreadable was cut by a kill while it was saved."""
    try:
        return "global_step" in json.loads((ck / "trainer_state.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def resumable_checkpoint(d: Path) -> Path | None:
    """The newest complete ``checkpoint-N`` folder under ``d`` (None when there is none). Newer
    incomplete ones (a kill during a save) are removed, so the resumed run rewrites them whole."""
    if not d.is_dir():
        return None
    cks = sorted(
        (p for p in d.glob("checkpoint-*") if p.name.split("-")[-1].isdigit()), key=lambda p: int(p.name.split("-")[-1])
    )
    while cks and not checkpoint_is_complete(cks[-1]):
        cut = cks.pop()
        log.warning("removing '%s': it was cut while being saved (no readable trainer_state.json)", cut)
        shutil.rmtree(cut)
    return cks[-1] if cks else None


def world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def whole_run_loss(log_history: list[dict], fallback: float) -> float:
    """The mean training loss over the whole run, resumed parts included: the mean of the logged
    per-interval losses (the Trainer's own ``training_loss`` covers only the current session, so after
    a resume it would describe the resumed part alone). ``fallback`` when nothing was logged."""
    losses = [float(h["loss"]) for h in log_history if "loss" in h]
    return sum(losses) / len(losses) if losses else float(fallback)


def settle_whole_run_loss(log_history: list[dict], fallback: float) -> float:
    """:func:`whole_run_loss`, also written into the history's end-of-training ``train_loss`` entry
    (which the Trainer fills with the current session's mean), so a resumed run's history reads like
    an uninterrupted one's."""
    loss = whole_run_loss(log_history, fallback)
    for h in log_history:
        if "train_loss" in h:
            h["train_loss"] = loss
    return loss
