"""Joint language-action training of the navigation VLA (``aqf train policy``; paper §3.4,
Supplement A.5-A.6).

A Hugging Face ``Trainer`` subclass runs the optimisation (AdamW, cosine LR with warmup, gradient
clipping, gradient accumulation, TensorBoard logs under ``OUT/logs``, checkpoints under
``OUT/checkpoints``, multi-process data parallel when launched with ``torchrun`` / ``accelerate
launch``). :class:`LossScheduleCallback` sets r and the language-side weights on the model at every
step. Each checkpoint is a complete policy folder (:mod:`aqf.model.checkpoint`) plus the Trainer's
optimizer, scheduler, RNG and callback state, so a re-run resumes exactly where it stopped; the
finished policy goes to ``OUT/policy`` and an open-loop report on held-out rows to ``OUT/metrics.json``.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from pathlib import Path

import torch

from aqf.data.provenance import load_labeled_dataset
from aqf.data.store import read_manifest
from aqf.errors import AQFError
from aqf.eval.open_loop import evaluate_open_loop, majority_direction, mean_chunk
from aqf.io import atomic_write_json, ensure_writable_dir
from aqf.model.checkpoint import load_action_weights, load_backbone_weights, read_policy_meta, save_policy
from aqf.model.compiled import gradients_taken_twice
from aqf.model.losses import LanguageLossWeights
from aqf.model.model_card import write_model_card
from aqf.model.modeling_vla import NavVLA
from aqf.model.policy_data import PolicyCollator, PolicyDataset, check_policy_table
from aqf.model.sequence import SequenceBuilder
from aqf.tracking import check_installed, tracker_env
from aqf.train.hf import (
    adamw,
    resumable_checkpoint,
    run_differences,
    run_folder,
    settle_whole_run_loss,
    train_or_restore,
    world_size,
)
from aqf.train.pretrain_backbone import split_by_episode
from aqf.train.schedules import LossSchedules, ScheduleConfig

RUN_RECORD = "run.json"


class TrainingDivergedError(AQFError):
    """The loss became NaN or infinite; training stopped and the last checkpoint was kept."""


def _schedules_from(value) -> LossSchedules:
    if isinstance(value, LossSchedules):
        return value
    return LossSchedules(**{k: ScheduleConfig(**v) for k, v in value.items()})


def _make_classes():
    from transformers import Trainer, TrainerCallback
    from transformers.trainer_callback import ExportableState

    class LossScheduleCallback(TrainerCallback, ExportableState):
        """Sets ``r_loss_weight`` and the language-loss weights on the model at every step boundary
        (and the step that seeds the diffusion noise); keeps the current values for logging."""

        def __init__(self, schedules: LossSchedules | dict, total_steps: int):
            self.schedules = _schedules_from(schedules)
            self.total_steps = int(total_steps)
            self.values: dict[str, float] = self.schedules.values(0, self.total_steps)

        def apply(self, model, step: int) -> None:
            self.values = self.schedules.values(step, self.total_steps)
            model.r_loss_weight = self.values["r_loss_weight"]
            model.lang_weights = LanguageLossWeights(**{k: v for k, v in self.values.items() if k != "r_loss_weight"})
            model.noise_step = int(step)

        def on_train_begin(self, args, state, control, model=None, **kw):
            self.apply(model, state.global_step)

        def on_step_begin(self, args, state, control, model=None, **kw):
            self.apply(model, state.global_step)

        def state(self) -> dict:
            return {
                "args": {"schedules": self.schedules.to_dict(), "total_steps": self.total_steps},
                "attributes": {"values": dict(self.values)},
            }

    class PolicyTrainer(Trainer):
        """``compute_loss`` runs the joint objective of :class:`~aqf.model.modeling_vla.NavVLA`, stops on a
        non-finite loss, logs every part of it and, every ``grad_norm_every`` steps, the backbone's
        gradient norm of L_action alone; checkpoints are policy folders."""

        def __init__(
            self,
            *args,
            run_cfg,
            schedule_callback: LossScheduleCallback,
            grad_norm_every: int = 0,
            compiled_batch: int | None = None,
            action_lr_scale: float = 1.0,
            backbone_lr_scale: float = 1.0,
            provenance: dict | None = None,
            **kwargs,
        ):
            super().__init__(*args, **kwargs)
            self.action_lr_scale = float(action_lr_scale)
            self.backbone_lr_scale = float(backbone_lr_scale)
            self.run_cfg = run_cfg
            self.provenance = dict(provenance or {})  # recorded in every checkpoint's aqf_policy.json
            self.schedule_callback = schedule_callback
            self.grad_norm_every = int(grad_norm_every)
            self.compiled_batch = compiled_batch  # the micro-batch the compiled graphs are for
            self._sums: dict[str, float] = {}
            self._counts: dict[str, int] = {}
            self._probed_step = -1

        def create_optimizer(self, *args, **kwargs):
            """AdamW with the backbone at ``backbone_lr_scale`` times the base rate and the interface +
            head (trained from scratch) at ``action_lr_scale`` times it; the LR schedule scales both."""
            if self.optimizer is None:
                groups = self.model.parameter_groups()
                wd, lr = self.args.weight_decay, self.args.learning_rate
                backbone = [p for g in ("vision_encoder", "language_backbone") for _, p in groups[g] if p.requires_grad]
                action = [p for g in ("interface", "head") for _, p in groups[g] if p.requires_grad]
                self.optimizer = adamw(
                    [
                        {"params": backbone, "lr": lr * self.backbone_lr_scale, "weight_decay": wd},
                        {"params": action, "lr": lr * self.action_lr_scale, "weight_decay": wd},
                    ],
                    lr=lr,
                )
            return self.optimizer

        def _record(self, metrics: dict[str, float]) -> None:
            for k, v in metrics.items():
                self._sums[k] = self._sums.get(k, 0.0) + float(v)
                self._counts[k] = self._counts.get(k, 0) + 1

        def _probe_grad_norm(self, module, out) -> None:
            step = self.state.global_step
            if (
                not self.grad_norm_every
                or step % self.grad_norm_every
                or step == self._probed_step
                or out.action_loss is None
                or not module.training
            ):
                return
            self._probed_step = step
            groups = module.parameter_groups()
            named = [(g, p) for g in ("vision_encoder", "language_backbone") for _, p in groups[g] if p.requires_grad]
            if not named:
                self._record({"grad_norm/backbone_action": 0.0})
                return
            sq = _group_grad_squares(out.action_loss, named)
            metrics = {
                "grad_norm/backbone_action": math.sqrt(sum(sq.values())),
                "grad_norm/vision_encoder_action": math.sqrt(sq["vision_encoder"]),
                "grad_norm/language_backbone_action": math.sqrt(sq["language_backbone"]),
            }
            if out.lang is not None and out.lang.total.requires_grad:
                # L_lang's norm beside it (unweighted, as L_action's): which loss moves the backbone
                sq = _group_grad_squares(out.lang.total, named)
                metrics["grad_norm/backbone_language"] = math.sqrt(sum(sq.values()))
                metrics["grad_norm/language_backbone_language"] = math.sqrt(sq["language_backbone"])
            self._record(metrics)

        def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
            # with train.policy.compile, an epoch's partial last batch runs eager: its new shapes
            # would compile graphs of their own (a minute or two), and the steps after them ran at
            # 0.85 s instead of 0.34 (study preset, measured 2026-12-21)
            rows = len(inputs["sample_ids"])
            eager = self.compiled_batch is not None and rows != self.compiled_batch
            with torch.compiler.set_stance("force_eager") if eager else contextlib.nullcontext():
                out = model(**inputs)
            if not torch.isfinite(out.loss):
                ids = inputs["sample_ids"].tolist()
                raise TrainingDivergedError(
                    f"non-finite loss ({float(out.loss.detach())}) at step {self.state.global_step + 1}, "
                    "batch of sample ids "
                    f"{ids[:16]}{' ...' if len(ids) > 16 else ''}; training stopped, the last checkpoint under "
                    f"{self.args.output_dir} is intact"
                )
            self._record(out.metrics())
            self._probe_grad_norm(self.accelerator.unwrap_model(model), out)
            return (out.loss, out) if return_outputs else out.loss

        def log(self, logs: dict[str, float], start_time: float | None = None) -> None:
            if "loss" in logs:  # training logs: add the averaged parts and the scheduled values
                logs.update({k: self._sums[k] / self._counts[k] for k in self._sums})
                logs.update({f"schedule/{k}": v for k, v in self.schedule_callback.values.items()})
                self._sums, self._counts = {}, {}
            super().log(logs, start_time)

        def _save(self, output_dir: str | None = None, state_dict: dict | None = None) -> None:
            if not self.args.should_save:
                return
            model = self.accelerator.unwrap_model(self.model)
            save_policy(
                model,
                output_dir or self.args.output_dir,
                self.run_cfg,
                step=self.state.global_step,
                extra=self.provenance,
            )
            torch.save(self.args, Path(output_dir or self.args.output_dir) / "training_args.bin")

        def _load_from_checkpoint(self, resume_from_checkpoint: str, model=None) -> None:
            model = self.accelerator.unwrap_model(model or self.model)
            load_backbone_weights(model, resume_from_checkpoint)
            load_action_weights(model, resume_from_checkpoint)

    return LossScheduleCallback, PolicyTrainer


def _group_grad_squares(loss: torch.Tensor, named: list[tuple[str, torch.nn.Parameter]]) -> dict[str, float]:
    """Squared gradient norm of ``loss`` per backbone group (``named``: (group, parameter)),
    the graph kept for the step's own backward."""
    grads = torch.autograd.grad(loss, [p for _, p in named], retain_graph=True, allow_unused=True)
    sq = {"vision_encoder": 0.0, "language_backbone": 0.0}
    for (g, _), gr in zip(named, grads):
        if gr is not None:
            sq[g] += float(gr.detach().float().pow(2).sum())
    return sq


def check_run_record(out: Path, record: dict, write: bool = True) -> None:
    """A run folder belongs to one config and data set; resuming it with another is refused.
    ``write`` records ``record`` in a folder that has none yet."""
    f = out / RUN_RECORD
    if (out / "aqf_dataset.json").is_file() or (out / "state.json").is_file() and not f.is_file():
        raise AQFError(f"'{out}' holds a dataset, not a training run; choose a new --out (nothing was written)")
    folder = run_folder(out, RUN_RECORD)
    if (out / "checkpoints").is_dir() and any((out / "checkpoints").iterdir()) and not f.is_file():
        raise AQFError(f"'{out}' has checkpoints but no {RUN_RECORD}; choose a new --out")
    old = folder.check(record, run_differences, foreign_ok=(".gitkeep", "logs"))
    if old is None and write:
        folder.write(record)


def warm_start(model: NavVLA, policy: str | Path) -> None:
    """Loads a policy folder's (or a training run's finished policy's) backbone, interface and head
    into ``model`` (``train.policy.init_from``); it must be a policy of the same interface and
    architecture (a mismatch names the first differing tensors)."""
    src = Path(policy)
    if (src / "policy" / "aqf_policy.json").is_file():  # a training run folder: its finished policy
        src = src / "policy"
    if not (src / "aqf_policy.json").is_file():
        raise AQFError(f"train.policy.init_from '{policy}' is not a policy folder (no aqf_policy.json)")
    meta = read_policy_meta(src)
    theirs = meta.get("interface")
    if theirs and theirs != model.cfg.interface:
        raise AQFError(
            f"train.policy.init_from '{policy}' holds a {theirs} policy, but this run trains {model.cfg.interface}"
        )
    load_backbone_weights(model, src)
    load_action_weights(model, src)


def train_policy(
    data: str | Path,
    out: str | Path,
    cfg,
    val: str | Path | None = None,
    steps: int | None = None,
    deepspeed: str | None = None,
    callbacks: list | None = None,
) -> dict:
    """Runs ``aqf train policy`` (see the module docstring); returns the metrics it wrote.

    ``steps`` overrides ``train.policy.steps``; ``deepspeed`` is a DeepSpeed config file (GPU
    clusters); ``callbacks`` are extra ``TrainerCallback`` objects (tests use them to interrupt)."""
    from transformers import TrainingArguments

    from aqf.typed_config import to_dict

    tp = cfg.train.policy
    trackers = check_installed(cfg.train.report_to)  # before any work
    if steps is not None:
        if int(steps) < 1:
            raise AQFError(f"steps must be >= 1, got {steps}")
        tp.steps = int(steps)
    out = Path(out)
    table, _ = load_labeled_dataset(data, cfg.data)
    check_policy_table(table, str(data))
    if val is not None:
        val_t, _ = load_labeled_dataset(val, cfg.data)
        train_t = table
        check_policy_table(val_t, str(val))
    else:
        train_t, val_t = split_by_episode(table, tp.val_fraction, cfg.seed)
    if tp.max_train_rows and len(train_t) > tp.max_train_rows:
        train_t = train_t.select(range(tp.max_train_rows))
    if len(train_t) == 0:
        raise AQFError(f"dataset '{data}' has no rows left to train on after holding out validation episodes")
    per_device, accum = tp.batch_for(cfg.policy.interface)
    cuda = torch.cuda.is_available()
    record = {
        "config": to_dict(cfg),
        "data": str(Path(data).resolve()),
        "val": str(Path(val).resolve()) if val else None,
    }
    # what every policy folder of this run records about its data (aqf_policy.json's provenance)
    dataset = {
        "train": record["data"],
        "val": record["val"],
        "train_rows": len(train_t),
        "identity": (read_manifest(Path(data)) or {}).get("identity"),
    }
    main_process = int(os.environ.get("RANK", "0")) == 0
    if main_process:
        check_run_record(out, record, write=False)
    # a bad backbone fails here, before anything is written
    model = NavVLA.from_config(cfg.policy, cfg.backbone, cfg.train.policy.routing, cfg.seed, "cuda" if cuda else "cpu")
    if tp.init_from:  # a warm start: a bad or mismatched folder fails here, before anything is written
        warm_start(model, tp.init_from)
    if main_process:
        ensure_writable_dir(out)
        check_run_record(out, record, write=True)
    builder = SequenceBuilder(model.processor, cfg.backbone)
    restore_eager = None
    if tp.compile:
        from aqf.model.compiled import compile_for_training

        parts, restore_eager = compile_for_training(model, tp.compile_parts)
        print(f"train.policy.compile: {', '.join(parts)} compile at the first steps (minutes)", flush=True)
    args = TrainingArguments(
        output_dir=str(out / "checkpoints"),
        max_steps=tp.steps,
        per_device_train_batch_size=per_device,
        gradient_accumulation_steps=accum,
        learning_rate=tp.lr,
        lr_scheduler_type=tp.lr_scheduler,
        warmup_steps=tp.warmup_ratio,
        weight_decay=tp.weight_decay,
        max_grad_norm=tp.max_grad_norm,
        logging_steps=min(tp.logging_steps, tp.steps),  # at least one logged loss (see train_or_restore)
        save_steps=tp.save_steps,
        save_total_limit=tp.save_total_limit,
        report_to=trackers or "none",
        run_name=out.name,
        remove_unused_columns=False,
        seed=cfg.seed,
        data_seed=cfg.seed,
        dataloader_num_workers=tp.loader_workers,
        dataloader_persistent_workers=tp.loader_workers > 0,  # their encode caches live on
        use_cpu=not cuda,
        bf16=cuda and cfg.backbone.dtype in ("auto", "bfloat16"),
        ddp_backend="gloo" if (world_size() > 1 and not cuda) else None,
        ddp_find_unused_parameters=True,
        deepspeed=deepspeed,
        disable_tqdm=False,
    )
    LossScheduleCallback, PolicyTrainer = _make_classes()
    sched = LossScheduleCallback(tp.schedules, tp.steps)
    last = resumable_checkpoint(out / "checkpoints")
    t0 = time.time()
    with tracker_env(trackers, out):
        trainer = PolicyTrainer(
            model=model,
            args=args,
            train_dataset=PolicyDataset(train_t, builder, cache_mb=tp.encode_cache_mb),
            data_collator=PolicyCollator(builder),
            callbacks=[sched, *(callbacks or [])],
            run_cfg=cfg,
            provenance={"dataset": dataset},
            schedule_callback=sched,
            grad_norm_every=tp.grad_norm_every,
            compiled_batch=per_device if tp.compile else None,
            action_lr_scale=tp.action_lr_scale,
            backbone_lr_scale=tp.backbone_lr_scale,
        )
        # the gradient-norm probe differentiates the action loss before backward() does
        with gradients_taken_twice(bool(tp.compile and tp.grad_norm_every)):
            result = train_or_restore(trainer, last, args.max_steps)
    train_s = time.time() - t0
    if restore_eager is not None:  # the evaluation below runs eager (its shapes would compile anew)
        restore_eager()
    metrics = {
        "steps": tp.steps,
        "interface": cfg.policy.interface,
        "routing": tp.routing,
        "batch_setup": [per_device, accum],
        "world_size": world_size(),
        "effective_batch": per_device * accum * world_size(),
        "train_loss": settle_whole_run_loss(trainer.state.log_history, result.training_loss),
        "train_seconds": round(train_s, 1),
        "compiled": bool(tp.compile),
        "resumed_from": str(last) if last else None,
        "train_rows": len(train_t),
        "val_rows": len(val_t),
    }
    metrics["main_process"] = trainer.is_world_process_zero()
    if metrics["main_process"]:
        model = trainer.accelerator.unwrap_model(trainer.model)
        save_policy(
            model,
            out / "policy",
            cfg,
            step=tp.steps,
            extra={"dataset": dataset, "train_seconds": metrics["train_seconds"]},
        )
        if len(val_t):
            metrics["open_loop"] = evaluate_open_loop(
                model,
                builder,
                val_t,
                tp.eval_rows,
                cfg.seed,
                mean_chunk(train_t),
                majority=majority_direction(train_t),
            )
            write_model_card(out / "policy", read_policy_meta(out / "policy"), open_loop=metrics["open_loop"])
        metrics["log_history"] = trainer.state.log_history
        atomic_write_json(out / "metrics.json", metrics)
    return metrics


__all__ = ["TrainingDivergedError", "evaluate_open_loop", "train_policy"]
