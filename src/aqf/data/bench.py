"""``aqf data bench``: measured data-generation speed. Target on the 2-core CPU machine:
samples_per_s >= 100 end to end (episodes, expert and recovery rollouts, segmentation, labels,
224x224 frames, encoding, shards, assembly and card) with the default workers."""

from __future__ import annotations

import copy
import os
import platform
import tempfile
import time
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the whole config is only a type hint here
    from aqf.config import AQFConfig


TARGETS = {"samples_per_s": (">=", 100.0)}


def _label_inputs(cfg: AQFConfig, episodes: int, seed: int):
    from aqf.data.labeler import LabelInput
    from aqf.data.landmarks import visible_objects
    from aqf.data.samples import episode_states
    from aqf.sim.scenarios import generate_episodes

    eps, worlds, _ = generate_episodes("objectnav", "train", episodes, seed + 77_000, cfg.sim)
    min_px = max(1, int(cfg.data.labeler.min_pixel_frac * cfg.sim.camera.width * cfg.sim.camera.height))
    inputs = []
    for i, ep in enumerate(eps):
        w = worlds[ep.scene_id]
        states, _ = episode_states(w, ep, cfg.sim, cfg.data.sampling, np.random.default_rng([seed, i]))
        r = w.renderer()
        for s in states:
            d = cfg.data.labeler.segmentation_downscale
            vis = visible_objects(r.segmentation(s.pose.x, s.pose.y, s.pose.yaw, d), w.scene, s.pose, min_px, d)
            inputs.append(
                LabelInput(s.chunk, s.pose, ep.object_category, "find it", vis, w.scene, cfg.sim.robot.radius)
            )
    for w in worlds.values():
        w.close()
    return inputs


def run_bench(cfg: AQFConfig, episodes: int = 64, workers: int | None = None, seed: int = 0) -> dict:
    from aqf.data.generate import generate_split
    from aqf.data.labeler import RuleLabeler

    cfg = copy.deepcopy(cfg)
    cfg.sim.camera.width = cfg.sim.camera.height = 224
    workers = cfg.data.dataset.workers if workers is None else workers
    out: dict = {"image_size": 224, "workers": workers, "episodes": episodes}
    with tempfile.TemporaryDirectory(prefix="aqf-data-bench-") as tmp:
        t = time.perf_counter()
        res = generate_split(
            "train", episodes, os.path.join(tmp, "ds"), cfg, workers=workers, seed=seed + 99, show_progress=False
        )
        wall = time.perf_counter() - t
        size = sum(f.stat().st_size for f in res.root.glob("data-*.arrow"))
    out["rows"] = res.rows
    out["seconds"] = wall
    out["samples_per_s"] = res.rows / wall
    out["bytes_per_sample"] = size / max(1, res.rows)
    inputs = _label_inputs(cfg, 4, seed)
    lab = RuleLabeler(cfg.data.labeler, cfg.data.motion)
    rng = np.random.default_rng(seed)
    t = time.perf_counter()
    for x in inputs:
        lab.label(x, rng)
    out["label_per_s"] = len(inputs) / (time.perf_counter() - t)
    out["machine"] = {
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
    }
    out["targets_met"] = {k: (out[k] >= v if op == ">=" else out[k] < v) for k, (op, v) in TARGETS.items()}
    return out
