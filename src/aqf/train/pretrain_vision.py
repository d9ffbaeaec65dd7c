"""Dense pretraining of the tiny backbone's vision tower (``aqf train vision``; phase 1 of
``aqf train backbone`` when ``train.vision.steps`` > 0).

Why: the VL pretraining alone leaves the tower close to its random initialisation, and the
language model's state carries no trace of where objects are (``docs/results/perception-probe``).
A real Qwen2.5-VL starts from a pretrained vision encoder; this stage gives the tiny one an
equivalent start from the simulator: per merged visual token, which object categories cover it
(:mod:`aqf.data.vision_frames`), learnt with a linear head that is discarded afterwards. The
language model is untouched (it keeps its initialisation).

Training uses the HF ``Trainer`` (cosine schedule with warmup, clipping, checkpoints under
``OUT/checkpoints``, a re-run resumes). Outputs: ``OUT/backbone`` (a whole backbone folder whose
tower is the pretrained one), ``OUT/metrics.json`` (held-out per-token category accuracy against
the majority category and against the untrained tower, both domains), ``OUT/run.json``.
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from aqf.data.vision_frames import VisionFrames, concat_frames, render_pool, render_vision_frames, token_coverage
from aqf.errors import AQFError
from aqf.io import atomic_write_json
from aqf.model.backbone import Backbone, backbone_from_config, save_backbone
from aqf.sim.objects import CATEGORIES
from aqf.train.configuration_train import VisionPretrainConfig
from aqf.train.hf import (
    pretraining_args,
    resumable_checkpoint,
    run_differences,
    run_folder,
    settle_whole_run_loss,
    train_or_restore,
)

# train.vision settings added after runs were made, with the value those runs had
LATER_SETTINGS: dict = {"position_weight": 0.0, "target": "presence", "domains": ["train"]}
DOMINANT_SHARE = 2.0  # an "object token" has one category covering >= DOMINANT_SHARE x min_coverage of it


class VisionTowerPretrainer(nn.Module):
    """The backbone's vision tower with a linear per-token category head and, when
    ``position_weight`` > 0, linear heads for each token's own column and row (all discarded after
    the stage).

    forward(pixel_values (B, P, D) patches of B equally sized frames, image_grid_thw (B, 3),
    labels (B, T, C) in {0, 1} or None) -> {"loss", "logits" (B, T, C)}; T = merged tokens per frame,
    row-major on the ``grid_hw`` = (rows, columns) merged-token grid.
    """

    def __init__(
        self,
        visual: nn.Module,
        n_categories: int,
        pos_weight: float,
        position_weight: float = 0.0,
        grid_hw: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        if position_weight > 0 and grid_hw is None:
            raise AQFError("a position target needs the merged-token grid (grid_hw)")
        self.visual = visual
        width = int(visual.config.out_hidden_size)
        self.head = nn.Linear(width, n_categories)
        self.register_buffer("pos_weight", torch.tensor(float(pos_weight)), persistent=False)
        self.position_weight = float(position_weight)
        self.column_head = self.row_head = None
        if self.position_weight > 0:
            rows, cols = int(grid_hw[0]), int(grid_hw[1])
            self.column_head, self.row_head = nn.Linear(width, cols), nn.Linear(width, rows)
            index = torch.arange(rows * cols)
            self.register_buffer("token_column", index % cols, persistent=False)
            self.register_buffer("token_row", index // cols, persistent=False)

    def tokens(self, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor) -> torch.Tensor:
        """(B, T, out_hidden_size) merged visual tokens, as the language model receives them."""
        b, p, d = pixel_values.shape
        out = self.visual(pixel_values.reshape(b * p, d).to(self.head.weight.dtype), grid_thw=image_grid_thw)
        return out.pooler_output.reshape(b, -1, out.pooler_output.shape[-1])

    def position_logits(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, columns) and (B, T, rows) logits of each token's own place on the grid."""
        return self.column_head(tokens), self.row_head(tokens)

    def forward(self, pixel_values, image_grid_thw, labels=None):
        tokens = self.tokens(pixel_values, image_grid_thw)
        logits = self.head(tokens)
        loss = None
        if labels is not None:
            loss = nn.functional.binary_cross_entropy_with_logits(
                logits, labels.to(logits.dtype), pos_weight=self.pos_weight
            )
            if self.column_head is not None:
                if tokens.shape[1] != len(self.token_column):
                    raise AQFError(
                        f"frames of {tokens.shape[1]} tokens; the position heads expect {len(self.token_column)}"
                    )
                col, row = self.position_logits(tokens)
                ce = nn.functional.cross_entropy
                position = ce(col.flatten(0, 1), self.token_column.repeat(len(col))) + ce(
                    row.flatten(0, 1), self.token_row.repeat(len(row))
                )
                loss = loss + self.position_weight * 0.5 * position
        return {"loss": loss, "logits": logits}


class TokenTargetDataset(Dataset):
    """Pre-processed frames (fp16 patches) with their per-token category targets."""

    def __init__(self, pixel_values: torch.Tensor, grid: torch.Tensor, targets: torch.Tensor) -> None:
        self.pixel_values, self.grid, self.targets = pixel_values, grid, targets

    def __len__(self) -> int:
        return len(self.pixel_values)

    def __getitem__(self, i: int) -> dict:
        return {"pixel_values": self.pixel_values[i].float(), "image_grid_thw": self.grid, "labels": self.targets[i]}


def encode_frames(bb: Backbone, frames: VisionFrames, chunk: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, P, D) fp16 patches of every frame and the frames' common (3,) patch grid."""
    proc = bb.processor.image_processor
    out, grid = [], None
    for i in range(0, len(frames), chunk):
        part = list(frames.images[i : i + chunk])
        enc = proc(images=part, return_tensors="pt")
        out.append(enc["pixel_values"].reshape(len(part), -1, enc["pixel_values"].shape[-1]).half())
        grid = enc["image_grid_thw"][0]
    return torch.cat(out), grid


def token_targets(frames: VisionFrames, grid: torch.Tensor, merge: int) -> np.ndarray:
    """(N, T, C) per-token category shares of the merged-token grid of ``grid`` (t, h, w patches)."""
    return token_coverage(frames.categories, (int(grid[1]) // merge, int(grid[2]) // merge))


def token_labels(coverage: np.ndarray, target: str, min_coverage: float) -> torch.Tensor:
    """(N, T, C) training targets from the per-token category shares: ``presence`` (bool, share >=
    ``min_coverage``) or ``coverage`` (the shares themselves, fp16)."""
    if target == "coverage":
        return torch.from_numpy(coverage.astype(np.float16))
    if target == "presence":
        return torch.from_numpy(coverage >= min_coverage)
    raise AQFError(f"unknown train.vision.target '{target}'")


def frames_dataset(
    bb: Backbone, frames: VisionFrames, vc: VisionPretrainConfig
) -> tuple[TokenTargetDataset, np.ndarray]:
    """The frames encoded for the tower with their per-token targets, and the (N, T, C) category
    shares the targets came from (what :func:`score_tower` scores against)."""
    pv, grid = encode_frames(bb, frames)
    coverage = token_targets(frames, grid, int(bb.model.config.vision_config.spatial_merge_size))
    return TokenTargetDataset(pv, grid, token_labels(coverage, vc.target, vc.min_coverage)), coverage


def tower_pretrainer(bb: Backbone, vc: VisionPretrainConfig, grid: torch.Tensor) -> VisionTowerPretrainer:
    """The stage's model around ``bb``'s tower for frames of patch grid ``grid`` (t, h, w)."""
    merge = int(bb.model.config.vision_config.spatial_merge_size)
    return VisionTowerPretrainer(
        bb.model.model.visual,
        len(CATEGORIES),
        vc.pos_weight,
        vc.position_weight,
        (int(grid[1]) // merge, int(grid[2]) // merge),
    )


@torch.no_grad()
def score_tower(
    model: VisionTowerPretrainer, ds: TokenTargetDataset, coverage: np.ndarray, min_coverage: float, majority: int
) -> dict:
    """Held-out scores: accuracy of the top category on object tokens (one category covers
    >= DOMINANT_SHARE x ``min_coverage``) beside always answering the ``majority`` category, and
    the presence F1 (sigmoid >= 0.5 against share >= ``min_coverage``)."""
    was = model.training
    model.eval()
    logits, columns_right = [], 0
    for i in range(0, len(ds), 128):
        pv = ds.pixel_values[i : i + 128].float()
        tokens = model.tokens(pv, ds.grid[None].repeat(len(pv), 1))
        logits.append(model.head(tokens))
        if model.column_head is not None:
            columns_right += int((model.position_logits(tokens)[0].argmax(-1) == model.token_column).sum())
    model.train(was)
    logit = torch.cat(logits).numpy()
    dom, share = coverage.argmax(-1), coverage.max(-1)
    obj = share >= DOMINANT_SHARE * min_coverage
    present, predicted = coverage >= min_coverage, logit >= 0.0
    tp = float((present & predicted).sum())
    scores = {
        "frames": len(ds),
        "object_tokens": int(obj.sum()),
        "object_token_accuracy": float((logit.argmax(-1) == dom)[obj].mean()) if obj.any() else float("nan"),
        "majority_category_baseline": float((dom[obj] == majority).mean()) if obj.any() else float("nan"),
        "presence_f1": 2 * tp / max(1.0, float(present.sum() + predicted.sum())),
    }
    if model.column_head is not None:
        scores["token_column_accuracy"] = columns_right / max(1, logit.shape[0] * logit.shape[1])
    return scores


def pretrain_vision(out: str | Path, cfg, steps: int | None = None, callbacks: list | None = None) -> dict:
    """Runs the stage (module docstring) into ``out``; returns the metrics it wrote. A finished
    folder is reused as it is (its metrics are returned)."""
    from transformers import Trainer

    vc: VisionPretrainConfig = cfg.train.vision
    n_steps = vc.steps if steps is None else int(steps)
    if n_steps < 1:
        raise AQFError(f"vision pretraining needs steps >= 1, got {n_steps} (train.vision.steps)")
    if cfg.backbone.source != "tiny":
        raise AQFError(
            f"vision pretraining builds the in-project tiny backbone; backbone.source is '{cfg.backbone.source}' "
            "(a loaded Qwen2.5-VL brings its own pretrained vision encoder: set train.vision.steps=0)"
        )
    out = Path(out)
    t_all = time.time()
    record = {
        "config": {
            "seed": cfg.seed,
            "backbone": asdict(cfg.backbone),
            "sim": asdict(cfg.sim),
            "train": {"vision": {**asdict(vc), "steps": n_steps}},
        }
    }
    folder = run_folder(out, "run.json", "a vision-pretraining run")
    old = folder.check(record, _differences, foreign_ok=None)
    if old is not None and (out / "metrics.json").is_file() and (out / "backbone").is_dir():
        done = json.loads((out / "metrics.json").read_text())
        if done.get("steps") == n_steps:
            return done
    bb = backbone_from_config(cfg.backbone, seed=cfg.seed)
    if old is None:
        folder.write(record)
    t0 = time.time()
    sets = {}
    workers = cfg.data.dataset.workers  # processes that render (the frames do not depend on it)
    with (
        tqdm(total=(vc.scenes + 2 * vc.eval_scenes) * vc.views_per_scene, desc="render frames", unit="frame") as bar,
        render_pool(workers) if workers > 1 else contextlib.nullcontext() as pool,
    ):
        parts = [
            (f"train:{d}", d, vc.scenes // len(vc.domains) + (i < vc.scenes % len(vc.domains)), 0)
            for i, d in enumerate(vc.domains)
        ]
        for name, domain, scenes, stream in (
            *parts,
            ("heldout", "train", vc.eval_scenes, 1),
            ("shifted", "shifted", vc.eval_scenes, 0),
        ):
            base = bar.n
            sets[name] = render_vision_frames(
                cfg.sim,
                domain,
                scenes,
                vc.views_per_scene,
                cfg.seed,
                stream,
                progress=lambda n: bar.update(base + n - bar.n),
                pool=pool,
            )
    # one training set; with the default single domain it is that domain's frames, as before
    sets = {"train": concat_frames([sets.pop(name) for name, *_ in parts]), **sets}
    render_s = time.time() - t0
    data, coverage = {}, {}
    for name, frames in sets.items():
        data[name], coverage[name] = frames_dataset(bb, frames, vc)
    train_cov = coverage["train"]
    obj = train_cov.max(-1) >= DOMINANT_SHARE * vc.min_coverage
    majority = int(np.bincount(train_cov.argmax(-1)[obj], minlength=len(CATEGORIES)).argmax()) if obj.any() else 0
    torch.manual_seed(cfg.seed)
    model = tower_pretrainer(bb, vc, data["train"].grid)
    before = {k: score_tower(model, data[k], coverage[k], vc.min_coverage, majority) for k in ("heldout", "shifted")}
    args = pretraining_args(
        out / "checkpoints",
        n_steps,
        vc.batch_size,
        vc.lr,
        vc.warmup_ratio,
        vc.weight_decay,
        vc.max_grad_norm,
        vc.logging_steps,
        vc.save_steps,
        cfg.seed,
    )
    last = resumable_checkpoint(out / "checkpoints")
    t0 = time.time()
    trainer = Trainer(model=model, args=args, train_dataset=data["train"], callbacks=list(callbacks or []))
    result = train_or_restore(trainer, last, n_steps)
    train_s = time.time() - t0
    model = trainer.model
    after = {k: score_tower(model, data[k], coverage[k], vc.min_coverage, majority) for k in ("heldout", "shifted")}
    bb.model.model.visual = model.visual
    save_backbone(bb, out / "backbone")
    metrics = {
        "steps": n_steps,
        "train_loss": settle_whole_run_loss(trainer.state.log_history, result.training_loss),
        "frames": {k: len(v) for k, v in sets.items()},
        "training_domains": list(vc.domains),
        "skipped_scenes": {k: v.skipped_scenes for k, v in sets.items() if v.skipped_scenes},
        "majority_category": CATEGORIES[majority],
        "render_seconds": round(render_s, 1),
        "train_seconds": round(train_s, 1),
        "resumed_from": str(last) if last else None,
        "heldout": after["heldout"],
        "shifted": after["shifted"],
        "untrained_tower": before,
        "backbone": str((out / "backbone").resolve()),
        "wall_seconds": round(time.time() - t_all, 1),
    }
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def _differences(old: dict, new: dict) -> list[str]:
    """Differences that forbid reusing or continuing a run; a folder made before a setting of
    :data:`LATER_SETTINGS` existed is the same run as one with that setting at its default."""
    old_vision = old.get("config", {}).get("train", {}).get("vision", {})
    new_vision = new["config"]["train"]["vision"]
    absent = [k for k, default in LATER_SETTINGS.items() if k not in old_vision and new_vision.get(k) == default]
    if absent:
        new = json.loads(json.dumps(new))
        for k in absent:
            new["config"]["train"]["vision"].pop(k, None)
    return [d for d in run_differences(old, new) if not d.startswith("config.train.vision.steps:")]


__all__ = [
    "VisionPretrainConfig",
    "VisionTowerPretrainer",
    "frames_dataset",
    "pretrain_vision",
    "score_tower",
    "tower_pretrainer",
]
