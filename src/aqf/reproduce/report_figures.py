"""Figures the study report adds to those of the evaluation and the analysis: training curves,
rollout frame strips (from the evaluation's GIFs) and per-scenario success across seeds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

from aqf.plotting import pyplot, save_figure, save_png


def training_curves(runs: dict[str, Path], path: Path) -> Path | None:
    """Total, action and language loss over steps of each training run (``metrics.json`` logs)."""
    series = {}
    for name, run in runs.items():
        f = run / "metrics.json"
        if not f.is_file():
            continue
        hist = [h for h in json.loads(f.read_text()).get("log_history", []) if "loss/total" in h]
        if hist:
            series[name] = hist
    if not series:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for name, hist in series.items():
        steps = [h["step"] for h in hist]
        for ax, key in zip(axes, ("loss/total", "loss/action", "loss/lang")):
            ax.plot(steps, [h.get(key, math.nan) for h in hist], label=name, lw=1.4)
    for ax, title in zip(axes, ("total loss", "action loss (diffusion)", "language loss")):
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def frame_strip(gif: Path, path: Path, frames: int = 4, width: int = 1400) -> Path | None:
    """``frames`` evenly spaced frames of a rollout GIF in time order: one row, or two columns when a
    frame is already wide (camera view beside the map); scaled to at most ``width`` pixels."""
    if not gif.is_file():
        return None
    with Image.open(gif) as im:
        n = getattr(im, "n_frames", 1)
        picks = sorted(set(np.linspace(0, n - 1, min(frames, n)).round().astype(int).tolist()))
        tiles = []
        for i in picks:
            im.seek(i)
            tiles.append(np.asarray(im.convert("RGB")))
    th, tw = tiles[0].shape[:2]
    cols = 2 if tw > 1.5 * th else len(tiles)
    while len(tiles) % cols:
        tiles.append(np.full_like(tiles[0], 255))
    strip = np.concatenate([np.concatenate(tiles[r : r + cols], axis=1) for r in range(0, len(tiles), cols)], axis=0)
    h, w = strip.shape[:2]
    if w > width:
        strip = np.asarray(Image.fromarray(strip).resize((width, max(1, round(h * width / w))), Image.LANCZOS))
    return save_png(strip, path)


def seed_success_bars(per_model: dict[str, dict[str, dict]], mode: str, path: Path) -> Path | None:
    """Per-scenario success (mean over seeds with the across-seed 95% interval) of each model."""
    models = [m for m, v in per_model.items() if v]
    if not models:
        return None
    scen = list(per_model[models[0]])
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    width = 0.8 / len(models)
    for j, m in enumerate(models):
        vals, lo, hi = [], [], []
        for sc in scen:
            r = per_model[m].get(sc)
            s = (r.get("seed") or r) if r else r
            v = 100 * (s["value"] if s else math.nan)
            vals.append(v)
            lo.append(v - 100 * s["lo"] if s and not math.isnan(s["lo"]) else 0)
            hi.append(100 * s["hi"] - v if s and not math.isnan(s["hi"]) else 0)
        x = np.arange(len(scen)) + j * width
        ax.bar(x, vals, width, yerr=[np.maximum(lo, 0), np.maximum(hi, 0)], capsize=3, label=m)
    ax.set_xticks(np.arange(len(scen)) + width * (len(models) - 1) / 2, scen, fontsize=8)
    ax.set_ylabel("task success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"Task success, {mode} instructions (mean over seeds, 95% interval)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


__all__ = ["training_curves", "frame_strip", "seed_success_bars"]
