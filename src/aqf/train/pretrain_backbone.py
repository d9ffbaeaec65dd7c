"""Vision-language pretraining of the tiny backbone on simulator frames (``aqf train backbone``).

Each dataset row gives three language-only examples (``aqf.data.vl_tasks``): a caption of the
visible objects with coarse positions, a grounding question, and instruction generation from image
and task. Training uses the HF ``Trainer`` (cosine schedule with warmup, gradient clipping,
TensorBoard logs under ``OUT/logs``, checkpoints under ``OUT/checkpoints``; a re-run resumes from the
last checkpoint). Afterwards the held-out grounding accuracy (exact answer) and instruction OOD rate
are measured by greedy generation on train-domain and shifted-domain images, next to the majority
answer's accuracy (the chance baseline), and the pretrained backbone is saved to ``OUT/backbone``.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from aqf.data.evidence import accuracy_by_goal_evidence, direction_scores, name_the_goal_baseline, row_context
from aqf.data.grammar import direction, longest_parsing_prefix
from aqf.data.provenance import load_labeled_dataset
from aqf.data.vl_tasks import GROUNDING_ANSWERS, TASK_KINDS, examples_for_row
from aqf.errors import AQFError, ConfigError
from aqf.io import atomic_write_json
from aqf.model.backbone import Backbone, backbone_from_config, save_backbone
from aqf.model.decoding import generate_instructions
from aqf.model.frozen_tower import FrozenTowerFeatures
from aqf.model.losses import LanguageLossWeights, language_loss
from aqf.model.routing import backbone_group
from aqf.model.sequence import SequenceBuilder, frame_array
from aqf.model.tokenizer import IM_END
from aqf.tracking import check_installed, tracker_env
from aqf.train.configuration_train import PretrainConfig, check_tower_start
from aqf.train.hf import (
    adamw,
    pretraining_args,
    resumable_checkpoint,
    run_differences,
    run_folder,
    settle_whole_run_loss,
    train_or_restore,
)


class VLTaskDataset(Dataset):
    """Item i is row i // K of a sample dataset as task ``kinds[i % K]``, encoded for the backbone;
    the kinds are caption, grounding and ``instruction_repeats`` copies of instruction generation."""

    def __init__(self, table, builder: SequenceBuilder, seed: int = 0, instruction_repeats: int = 1) -> None:
        self.table, self.builder, self.seed = table, builder, seed
        self.kinds = TASK_KINDS[:-1] + (TASK_KINDS[-1],) * int(instruction_repeats)

    def __len__(self) -> int:
        return len(self.table) * len(self.kinds)

    def example_of(self, row_index: int, kind: str):
        row = self.table[row_index]
        ex = examples_for_row(row, np.random.default_rng([self.seed, row_index]))[TASK_KINDS.index(kind)]
        return row, ex

    def example(self, i: int):
        return self.example_of(i // len(self.kinds), self.kinds[i % len(self.kinds)])

    def __getitem__(self, i: int):
        row, ex = self.example(i)
        return self.builder.encode(frame_array(row["image"]), ex.prompt, ex.answer, ex.kind)


def split_by_episode(table, fraction: float, seed: int):
    """(train, held-out) row subsets with whole episodes on either side."""
    eps = sorted(set(table["episode_id"]))
    rng = np.random.default_rng(seed)
    held = (
        set(rng.choice(eps, size=max(1, int(round(fraction * len(eps)))), replace=False).tolist())
        if fraction
        else set()
    )
    ids = table["episode_id"]
    tr = [i for i, e in enumerate(ids) if e not in held]
    va = [i for i, e in enumerate(ids) if e in held]
    return table.select(tr), table.select(va)


def _make_trainer_class():
    from transformers import Trainer
    from transformers.modeling_outputs import BaseModelOutputWithPooling

    class BackboneTrainer(Trainer):
        """Trainer whose loss is :func:`language_loss` with settable weights."""

        def __init__(
            self,
            *args,
            loss_weights: LanguageLossWeights,
            boundary_ids: tuple[int, int],
            vision_lr_scale: float = 1.0,
            tower_cache_mb: float = 0.0,
            **kwargs,
        ):
            super().__init__(*args, **kwargs)
            self.vision_lr_scale = vision_lr_scale
            self.tower_features = None
            if vision_lr_scale == 0:  # a frozen tower: no gradient, so autograd skips its backward
                for n, p in self.model.named_parameters():
                    if backbone_group(n) == "vision_encoder":
                        p.requires_grad_(False)
                if tower_cache_mb > 0:  # and its features are computed once per frame
                    self.tower_features = FrozenTowerFeatures(self.model.model.visual, tower_cache_mb)
            self.loss_weights = loss_weights
            self.boundary_ids = boundary_ids

        def create_optimizer(self, *args, **kwargs):
            """AdamW with the vision tower at ``vision_lr_scale`` times the base rate: a vision tower
            trained from scratch at the LM's rate drifts faster than the LM can learn to read it
            (at 0 the tower is frozen and not in the optimizer)."""
            if self.optimizer is None:
                decay = self.args.weight_decay
                vis, rest = [], []
                for n, p in self.model.named_parameters():
                    if p.requires_grad:
                        (vis if backbone_group(n) == "vision_encoder" else rest).append(p)
                groups = [{"params": rest, "lr": self.args.learning_rate, "weight_decay": decay}]
                if vis:
                    groups.append(
                        {"params": vis, "lr": self.args.learning_rate * self.vision_lr_scale, "weight_decay": decay}
                    )
                self.optimizer = adamw(groups, lr=self.args.learning_rate)
            return self.optimizer

        def _load_from_checkpoint(self, resume_from_checkpoint, model=None):
            """Resume with the checkpoint's weights. transformers 5 saves Qwen2.5-VL under its original
            key names (``model.layers.*``, ``visual.*``), which the Trainer's own ``load_state_dict(...,
            strict=False)`` silently skips, so a resumed run restarted from the initial weights (with the
            trained optimizer state). ``from_pretrained`` maps the names; every key must then match."""
            from transformers import Qwen2_5_VLForConditionalGeneration

            model = model if model is not None else self.model
            dtype = next(model.parameters()).dtype
            src = Qwen2_5_VLForConditionalGeneration.from_pretrained(resume_from_checkpoint, dtype=dtype)
            model.load_state_dict(src.state_dict(), strict=True)

        def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
            labels = inputs.pop("labels")
            if self.tower_features is not None and "pixel_values" in inputs:
                feats = self.tower_features(inputs.pop("pixel_values"), inputs["image_grid_thw"])
                inputs["mm_encoder_outputs"] = {"image": BaseModelOutputWithPooling(pooler_output=feats)}
            out = model(**inputs)
            loss = language_loss(out.logits, labels, *self.boundary_ids, self.loss_weights)
            return (loss.total, out) if return_outputs else loss.total

    return BackboneTrainer


@torch.no_grad()
def evaluate_backbone(bb: Backbone, builder: SequenceBuilder, table, rows: int, seed: int, batch: int = 16) -> dict:
    """Grounding accuracy (with the majority-answer baseline) and instruction OOD / exact-match rates."""
    model, tok = bb.model.eval(), bb.tokenizer
    ds = VLTaskDataset(table, builder, seed)
    n = min(rows, len(table))
    idx = np.random.default_rng(seed).choice(len(table), size=n, replace=False) if n < len(table) else np.arange(n)
    ground, instr = [], []
    for r in idx.tolist():
        ground.append(ds.example_of(r, "grounding"))
        instr.append(ds.example_of(r, "instruction"))
    answers, by_form = [], {"category": [], "colour and category": []}
    for s in range(0, n, batch):
        part = ground[s : s + batch]
        b = builder.collate([builder.encode_prompt(frame_array(r["image"]), ex.prompt) for r, ex in part], "left")
        out = model.generate(
            input_ids=b["input_ids"],
            attention_mask=b["attention_mask"],
            pixel_values=b["pixel_values"],
            image_grid_thw=b["image_grid_thw"],
            mm_token_type_ids=b["mm_token_type_ids"],
            max_new_tokens=6,
            do_sample=False,
        )
        for (r, ex), seq in zip(part, out[:, b["input_ids"].shape[1] :]):
            text = tok.decode(seq, skip_special_tokens=False).split(IM_END)[0].strip()
            answers.append(ex.answer)
            by_form["colour and category" if ex.names_color else "category"].append(text == ex.answer)
    majority = Counter(answers).most_common(1)[0][1] if answers else 0
    competence = instruction_competence(model, tok, builder, [r for r, _ in instr], batch)
    correct = sum(sum(hits) for hits in by_form.values())
    return {
        "rows": int(n),
        "grounding_accuracy": correct / max(1, n),
        "grounding_majority_baseline": majority / max(1, n),
        "grounding_answers": dict(Counter(answers)),
        "grounding_accuracy_by_question": {k: float(np.mean(v)) for k, v in by_form.items() if v},
        "instruction_ood_rate": competence["ood_rate"],
        "instruction_exact_match": competence["exact_match"],
        "instruction": competence,
    }


@torch.no_grad()
def instruction_competence(model, tok, builder: SequenceBuilder, rows: list, batch: int = 16) -> dict:
    """Greedy instructions generated for ``rows`` (frame + task): direction accuracy against each
    row's label with the majority-direction baseline, OOD rate, confusion matrix, exact match and the
    most common generated strings, and the accuracy within each goal-evidence group (goal not in view,
    in view, near) beside a perfect perceiver of the goal. A generated text is read by the
    longest-parsing-prefix rule and an object template resolved through the objects visible in the
    row's frame."""
    label_dirs, predicted, ood, texts, exact = [], [], [], Counter(), 0
    towards = named = 0
    for s in range(0, len(rows), batch):
        part = rows[s : s + batch]
        b = builder.collate([builder.encode_prompt(frame_array(r["image"]), r["task"]) for r in part], "left")
        g = generate_instructions(model, tok, b, max_new_tokens=builder.cfg.max_new_tokens, build_pack=False)
        for r, text, bad in zip(part, g.texts, g.ood):
            instr = longest_parsing_prefix(text)
            label_dirs.append(r["direction"])
            predicted.append(None if instr is None else direction(instr, row_context(r["visible_objects"])))
            ood.append(bool(bad))
            texts[text] += 1
            if instr is not None and instr.template == "move_towards":
                towards += 1
                named += int(instr.target.category == r["object_category"])
            exact += int(text == r["instruction"])
    out = direction_scores(label_dirs, predicted, ood)
    out["name_the_goal_baseline"] = name_the_goal_baseline(rows)
    out["by_goal_evidence"] = accuracy_by_goal_evidence(rows, predicted)
    # of the generated "move towards X", the share whose X is the task's goal (the noun copied from the task)
    out["move_towards_names_task_goal"] = named / towards if towards else float("nan")
    out["exact_match"] = exact / max(1, len(rows))
    out["top_generated"] = dict(texts.most_common(8))
    return out


def pretrain_backbone(
    data: str | Path,
    out: str | Path,
    cfg,
    val: str | Path | None = None,
    shifted: str | Path | None = None,
    steps: int | None = None,
    command: str | None = None,
    callbacks: list | None = None,
) -> dict:
    """Runs the pretraining stage (see the module docstring); returns the metrics it wrote.
    ``callbacks``: extra ``TrainerCallback`` objects (tests use them to interrupt a run)."""
    pc: PretrainConfig = cfg.train.backbone
    vc = cfg.train.vision
    vision_phase = vc.steps_for(cfg.backbone.source) > 0
    check_tower_start(cfg.train, cfg.backbone.source)
    trackers = check_installed(cfg.train.report_to)  # before any work
    out = Path(out)
    t_all = time.time()
    loaded = {
        role: load_labeled_dataset(path, cfg.data)[0]
        for role, path in (("data", data), ("val", val), ("shifted", shifted))
        if path is not None
    }
    table = loaded["data"]
    if val is not None:
        train_t, val_t = table, loaded["val"]
    else:
        train_t, val_t = split_by_episode(table, pc.val_fraction, cfg.seed)
    if len(train_t) == 0:
        raise AQFError(f"dataset '{data}' has no rows to train on")
    shifted_t = loaded.get("shifted")
    record = {
        "config": {
            "seed": cfg.seed,
            "backbone": asdict(cfg.backbone),
            "data": asdict(cfg.data),
            # the vision phase is recorded only when it runs, so runs of earlier releases still match
            "train": {"backbone": asdict(pc)} | ({"vision": asdict(vc)} if vision_phase else {}),
        },
        **{
            role: str(Path(p).resolve()) if p is not None else None
            for role, p in (("data", data), ("val", val), ("shifted", shifted))
        },
    }
    folder = run_folder(out, "run.json", "a backbone run")
    # folders of earlier releases had no record: adopted as they are (foreign_ok=None)
    new_record = folder.check(record, run_differences, foreign_ok=None) is None
    n_steps = pc.steps if steps is None else int(steps)
    if n_steps < 1:
        raise ConfigError(f"steps must be >= 1, got {n_steps}")
    bb = backbone_from_config(cfg.backbone, seed=cfg.seed)  # a bad backbone fails before anything is written
    if new_record:
        folder.write(record)
    vision = None
    if vision_phase:  # phase 1: the tower's dense pretraining (reused when already finished)
        from aqf.model.backbone import load_backbone
        from aqf.train.pretrain_vision import pretrain_vision

        vision = pretrain_vision(out / "vision", cfg)
        bb = load_backbone(vision["backbone"], cfg.backbone)
    builder = SequenceBuilder(bb.processor, cfg.backbone)
    ids = bb.ids
    args = pretraining_args(
        out / "checkpoints",
        n_steps,
        pc.batch_size,
        pc.lr,
        pc.warmup_ratio,
        pc.weight_decay,
        pc.max_grad_norm,
        pc.logging_steps,
        pc.save_steps,
        cfg.seed,
        report_to=trackers,
        run_name=out.name,
        # one process encodes the next batches (frames -> patches, token ids) while this one trains:
        # measured 0.60 s instead of 0.67 s per batch-32 step on 2 cores, the same losses
        loader_workers=1 if cfg.data.dataset.workers > 1 else 0,
    )
    last = resumable_checkpoint(out / "checkpoints")
    t0 = time.time()
    with tracker_env(trackers, out):  # read by the trackers' callbacks when the Trainer is built
        trainer = _make_trainer_class()(
            model=bb.model,
            args=args,
            train_dataset=VLTaskDataset(train_t, builder, cfg.seed, pc.instruction_repeats),
            data_collator=lambda xs: builder.collate(xs, "right"),
            loss_weights=LanguageLossWeights(format_weight=pc.format_weight),
            boundary_ids=(ids.instr_start, ids.instr_end),
            vision_lr_scale=pc.vision_lr_scale,
            tower_cache_mb=pc.frozen_tower_cache_mb,
            callbacks=list(callbacks or []),
        )
        result = train_or_restore(trainer, last, args.max_steps)
    train_s = time.time() - t0
    bb.model = trainer.model
    save_backbone(bb, out / "backbone", cfg.backbone)
    metrics = {
        "command": command or command_line(),
        "steps": n_steps,
        "train_loss": settle_whole_run_loss(trainer.state.log_history, result.training_loss),
        "train_seconds": round(train_s, 1),
        "resumed_from": str(last) if last else None,
        "train_rows": len(train_t),
        "frozen_tower_features": trainer.tower_features.stats() if trainer.tower_features else None,
        "config": {**asdict(pc), "steps": n_steps},
        "vision": _vision_summary(vision),
        "eval": {},
    }
    metrics.update(held_out_report(bb, builder, val_t, shifted_t, pc.eval_rows, cfg.seed))
    metrics["wall_seconds"] = round(time.time() - t_all, 1)
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def _vision_summary(vision: dict | None) -> dict | None:
    """What the report and metrics keep of the vision phase (None when it did not run)."""
    if vision is None:
        return None
    keep = ("steps", "frames", "training_domains", "majority_category", "render_seconds", "train_seconds")
    keep += ("heldout", "shifted")
    return {k: vision[k] for k in keep if k in vision} | {"untrained_tower": vision["untrained_tower"]}


def held_out_report(bb: Backbone, builder: SequenceBuilder, val_t, shifted_t, rows: int, seed: int) -> dict:
    """``eval`` (grounding, per domain) and ``instruction`` (competence: ``val`` = held-out train
    domain, ``shifted``) of a backbone on its held-out splits."""
    out: dict = {"eval": {}, "instruction": {}}
    for name, key, t in (("train_domain_heldout", "val", val_t), ("shifted", "shifted", shifted_t)):
        if t is not None and len(t):
            out["eval"][name] = evaluate_backbone(bb, builder, t, rows, seed)
            out["instruction"][key] = out["eval"][name].pop("instruction")
    return out


def evaluate_saved_backbone(
    path: str | Path,
    cfg,
    val: str | Path,
    shifted: str | Path | None = None,
    out: str | Path | None = None,
    command: str | None = None,
) -> dict:
    """The held-out report of a saved backbone folder (``aqf backbone evaluate``); written to ``out``
    (a JSON file) when given."""
    from aqf.model.backbone import load_backbone

    tables = {
        role: load_labeled_dataset(p, cfg.data)[0] for role, p in (("val", val), ("shifted", shifted)) if p is not None
    }
    bb = load_backbone(path, cfg.backbone)
    t0 = time.time()
    report = held_out_report(
        bb,
        SequenceBuilder(bb.processor, cfg.backbone),
        tables.get("val"),
        tables.get("shifted"),
        cfg.train.backbone.eval_rows,
        cfg.seed,
    )
    report = {
        "command": command or command_line(),
        "backbone": str(Path(path).resolve()),
        **report,
        "eval_seconds": round(time.time() - t0, 1),
    }
    if out is not None:
        atomic_write_json(out, report)
    return report


def command_line() -> str:
    """How this process was started (recorded next to the numbers it made, when the caller does not
    say; the CLI passes the ``aqf ...`` command itself)."""
    import shlex
    import sys

    return " ".join(shlex.quote(a) for a in [Path(sys.argv[0]).name] + sys.argv[1:])


__all__ = ["PretrainConfig", "pretrain_backbone", "evaluate_backbone", "VLTaskDataset", "GROUNDING_ANSWERS"]
