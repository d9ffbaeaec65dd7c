"""Small helpers around the Hugging Face ``Trainer`` shared by the training stages."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

from aqf.run_folder import RunFolder, config_differences

log = logging.getLogger(__name__)


def adamw(groups: list, lr: float):
    """``torch.optim.AdamW`` over parameter ``groups`` (or a parameter list), with torch's fused
    kernel where every parameter lives on a CPU or CUDA device (the ``Trainer``'s own default,
    ``adamw_torch_fused``): one kernel per parameter group instead of a loop of small ops - the
    optimizer step of a study policy (6.6 M parameters in 378 tensors, clipping included) took
    15 ms instead of 36-39 on this 2-core CPU (2026-12-21). The update is AdamW's, to float rounding."""
    import torch

    params = [p for g in groups for p in (g["params"] if isinstance(g, dict) else [g])]
    fused = all(p.device.type in ("cpu", "cuda") for p in params) or None
    return torch.optim.AdamW(groups, lr=lr, fused=fused)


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


def checkpoint_step(ck: Path) -> int:
    return int(Path(ck).name.split("-")[-1])


def train_or_restore(trainer, last: Path | None, max_steps: int):
    """``trainer.train()``, resuming from ``last`` — or, when ``last`` already holds step
    ``max_steps`` (a finished run started again), its weights and state without training: the
    Trainer's own resume would take one more optimizer step there. Returns the Trainer's
    ``TrainOutput`` (one built from the restored state in the second case, with the end-of-training
    history entry an uninterrupted run has)."""
    from transformers.trainer_callback import TrainerState
    from transformers.trainer_utils import TrainOutput

    if last is None or checkpoint_step(last) < max_steps:
        return trainer.train(resume_from_checkpoint=str(last) if last else None)
    trainer._load_from_checkpoint(str(last))
    trainer.state = TrainerState.load_from_json(str(Path(last) / "trainer_state.json"))
    loss = whole_run_loss(trainer.state.log_history, float("nan"))
    metrics = {
        "train_runtime": 0.0,
        "train_samples_per_second": 0.0,
        "train_steps_per_second": 0.0,
        "total_flos": float(trainer.state.total_flos),
        "train_loss": loss,
    }
    trainer.state.log_history.append({**metrics, "epoch": trainer.state.epoch, "step": trainer.state.global_step})
    return TrainOutput(trainer.state.global_step, loss, metrics)


def run_folder(out: Path, record: str = "run.json", what: str = "a run") -> RunFolder:
    """A training run folder (both trainers): ``record`` holds its config and data."""
    return RunFolder(
        out,
        record,
        f"{what} with a different config or data",
        "choose a new --out (resuming it would mix two runs)",
        foreign_remedy="choose a new --out",
    )


def run_differences(old: dict, new: dict) -> list[str]:
    """The config and data differences that forbid continuing a run; a longer or shorter run may
    continue the same one (the LR schedule then follows the new length), and neither the settings
    that change only speed (:data:`aqf.typed_config.SPEED_ONLY_KEYS`) nor a config field added since
    the old record, at its default, is a difference (:func:`aqf.typed_config.result_differences`)."""
    from aqf.config import AQFConfig
    from aqf.typed_config import result_differences, to_dict

    diffs = result_differences(old.get("config"), new.get("config"), to_dict(AQFConfig()))
    diffs += config_differences(
        {k: v for k, v in old.items() if k != "config"}, {k: v for k, v in new.items() if k != "config"}
    )
    return [d for d in diffs if not d.startswith(("config.train.policy.steps:", "config.train.backbone.steps:"))]


def pretraining_args(
    output_dir: Path,
    steps: int,
    batch_size: int,
    lr: float,
    warmup_ratio: float,
    weight_decay: float,
    max_grad_norm: float,
    logging_steps: int,
    save_steps: int,
    seed: int,
    report_to: list[str] | None = None,
    run_name: str | None = None,
    loader_workers: int = 0,
):
    """``TrainingArguments`` of the two pretraining stages (vision tower, backbone): cosine LR with
    warmup, clipping, the last two checkpoints kept, seeded data order. ``loader_workers``: DataLoader
    processes that encode the next batches while this one trains (0: in-process; the batches are the
    same either way, since the sampler stays in this process and an item depends on its index only).
    ``logging_steps`` is capped at ``steps`` so a run restored at its end (``train_or_restore``)
    still has a logged loss."""
    import torch
    from transformers import TrainingArguments

    return TrainingArguments(
        output_dir=str(output_dir),
        max_steps=steps,
        per_device_train_batch_size=batch_size,
        learning_rate=lr,
        lr_scheduler_type="cosine",
        warmup_steps=warmup_ratio,
        weight_decay=weight_decay,
        max_grad_norm=max_grad_norm,
        logging_steps=min(logging_steps, steps),
        save_steps=save_steps,
        save_total_limit=2,
        report_to=report_to or "none",
        run_name=run_name,
        remove_unused_columns=False,
        seed=seed,
        data_seed=seed,
        dataloader_num_workers=loader_workers,
        dataloader_persistent_workers=loader_workers > 0,
        use_cpu=not torch.cuda.is_available(),
        disable_tqdm=False,
    )
