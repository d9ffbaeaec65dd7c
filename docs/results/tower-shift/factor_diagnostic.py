"""Which part of the visual shift breaks the vision tower? (issue 17, docs/results/tower-shift)

The study tower names the category of 72% of the held-out object tokens in the training domain
and 43% in the shifted one (always "door": 40%). The shifted domain changes six things at once
(``aqf.sim.domains``): object shape variants, the colour palette, floor and wall textures,
lighting, camera height / field of view, and sensor noise / blur. This script renders the same
held-out training-domain scenes (layouts, poses) with one of those factors taken from ``shifted``
at a time and scores a phase-1 checkpoint (tower + its discarded category head) on each, with
phase 1's own rule (``score_tower``).

Usage: python factor_diagnostic.py CHECKPOINT_DIR OUT.json [--scenes 40] [--views 40] [--set k=v ...]
  CHECKPOINT_DIR: a phase-1 Trainer checkpoint (``.../vision/checkpoints/checkpoint-2000``)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from aqf.config import load_config
from aqf.data.vision_frames import render_vision_frames
from aqf.io import atomic_write_json
from aqf.model.backbone import backbone_from_config
from aqf.sim import domains
from aqf.sim.objects import CATEGORIES
from aqf.train.pretrain_vision import DOMINANT_SHARE, frames_dataset, score_tower, tower_pretrainer

# factor -> the DomainSpec fields taken from the shifted domain
FACTORS: dict[str, tuple[str, ...]] = {
    "none (training domain)": (),
    "object shape variants": ("object_variants",),
    "colour palette": ("palette",),
    "floor and wall textures": ("floor_textures", "wall_textures"),
    "lighting": ("light_intensity", "light_tints", "ambient"),
    "camera height and field of view": ("camera_height_jitter", "hfov_jitter_deg"),
    "sensor noise and blur": ("noise_std", "blur_prob"),
    "everything but the shapes": (
        "palette",
        "floor_textures",
        "wall_textures",
        "light_intensity",
        "light_tints",
        "ambient",
        "camera_height_jitter",
        "hfov_jitter_deg",
        "noise_std",
        "blur_prob",
    ),
}


def hybrid(fields: tuple[str, ...]) -> domains.DomainSpec:
    """The training domain (its name and layout seeds) with ``fields`` taken from ``shifted``."""
    return dataclasses.replace(domains.TRAIN, **{f: getattr(domains.SHIFTED, f) for f in fields})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--views", type=int, default=40)
    ap.add_argument("--set", action="append", default=[], help="a study-preset override")
    ap.add_argument("--also-shifted", action="store_true", help="score the shifted domain itself as well")
    args = ap.parse_args()
    cfg = load_config("study", args.set)
    vc = cfg.train.vision
    bb = backbone_from_config(cfg.backbone, seed=cfg.seed)
    model = None
    # phase 1's training-majority category, from the stage's metrics beside its checkpoints
    stage_metrics = Path(args.checkpoint).resolve().parent.parent / "metrics.json"
    if not stage_metrics.is_file():
        raise SystemExit(f"error: {stage_metrics} not found: CHECKPOINT_DIR must lie in a finished phase-1 folder")
    stage_majority = json.loads(stage_metrics.read_text())["majority_category"]
    results, t0 = {}, time.time()
    runs = [(name, fields, "train") for name, fields in FACTORS.items()]
    if args.also_shifted:
        runs.append(("the shifted domain itself", (), "shifted"))
    train_spec = domains.TRAIN
    try:
        for name, fields, domain in runs:
            domains.DOMAINS["train"] = hybrid(fields)
            # stream 1: the held-out scenes of phase 1 (stream 0 of shifted for the shifted domain)
            frames = render_vision_frames(
                cfg.sim, domain, args.scenes, args.views, cfg.seed, 1 if domain == "train" else 0
            )
            ds, coverage = frames_dataset(bb, frames, vc)
            if model is None:
                model = tower_pretrainer(bb, vc, ds.grid)
                missing, unexpected = model.load_state_dict(
                    load_file(str(Path(args.checkpoint) / "model.safetensors")), strict=False
                )
                if missing or unexpected:
                    raise SystemExit(
                        f"error: checkpoint keys differ: missing {missing[:3]}, unexpected {unexpected[:3]}"
                    )
            obj = coverage.max(-1) >= DOMINANT_SHARE * vc.min_coverage
            majority = CATEGORIES.index(stage_majority)
            scores = score_tower(model, ds, coverage, vc.min_coverage, majority)
            scores["fields_from_shifted"] = list(fields)
            scores["domain"] = domain
            scores["object_token_category_counts"] = np.bincount(
                coverage.argmax(-1)[obj], minlength=len(CATEGORIES)
            ).tolist()
            results[name] = scores
            print(
                f"{name:36s} object-token accuracy {scores['object_token_accuracy']:.3f} "
                f"(door {scores['majority_category_baseline']:.3f}) F1 {scores['presence_f1']:.3f} "
                f"[{time.time() - t0:.0f} s]",
                flush=True,
            )
    finally:
        domains.DOMAINS["train"] = train_spec
    atomic_write_json(
        args.out,
        {
            "checkpoint": str(args.checkpoint),
            "scenes": args.scenes,
            "views_per_scene": args.views,
            "seed": cfg.seed,
            "overrides": args.set,
            "categories": list(CATEGORIES),
            "factors": results,
            "seconds": round(time.time() - t0, 1),
        },
    )


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()
    print(json.dumps({"done": True}))
