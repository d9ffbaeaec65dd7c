"""Does the Action QFormer's cross-attention find the named object? On the object-grounding probe's
views ("move towards the X" for each object of the room, the instruction given), the share of the
queries' image attention (last layer, averaged over queries and heads) that falls on the merged
tokens covered by the named object, beside the share on the tokens of the other objects of the same
view, and beside those tokens' share of the frame (what uniform attention would give). The paired
test: the attention on an object's tokens when it is named minus the mean attention on the same
tokens when another object of the view is named. A policy that grounds X puts more of its attention
on X's tokens when X is named than when another object is (paired difference > 0):

    .venv/bin/python docs/results/policy-3k/object_attention.py OUT.json NAME=RUN/policy [NAME=RUN/policy ...]
"""

import sys

import numpy as np
import torch

from aqf.data.vision_frames import token_coverage
from aqf.eval.evaluate import load_for_eval
from aqf.eval.probes import probe_items
from aqf.model.sequence import SequenceBuilder
from aqf.sim.render import SceneRenderer


def attention_stats(checkpoint: str) -> dict:
    lp, cfg = load_for_eval(checkpoint, None, [])
    model = lp.model.eval()
    if not hasattr(model.interface, "encode_queries"):
        sys.exit(f"error: {checkpoint} is not an Action QFormer policy")
    items = [it for it in probe_items(cfg.eval.probes, cfg.sim.robot.radius) if it.family == "object_grounding"]
    builder = SequenceBuilder(model.processor, model.backbone_cfg)
    on_named, on_other, area_named, area_other = [], [], [], []
    views: dict[tuple, dict] = {}  # (scene, view) -> {"att": {named object: attention}, "tokens": {object: mask}}
    renderers: dict[str, SceneRenderer] = {}
    try:
        for it in items:
            r = renderers.get(it.scene.name)
            if r is None:
                r = renderers[it.scene.name] = SceneRenderer(it.scene, cfg.sim.camera, cfg.sim.render, seed=cfg.seed)
            rgb = r.rgb(it.pose.x, it.pose.y, it.pose.yaw, rng=np.random.default_rng([cfg.seed, it.key, 1]))
            seg = r.segmentation(it.pose.x, it.pose.y, it.pose.yaw)  # scene-object index per pixel
            batch = builder.collate([builder.encode(rgb, it.task, it.instruction)], "right")
            with torch.no_grad():
                pack = model.encode(batch)
                maps = model.interface(pack, need_weights=True).cross_attention  # (1, K, M, N_I)
            grid = pack.image_grid[0].tolist()
            att = maps[0, -1].mean(0)[: grid[0] * grid[1]].float().numpy()  # last layer, mean over queries
            att = att / att.sum()
            target = int(it.target.split("_")[1])
            cover = token_coverage(seg[None], grid, n_categories=len(it.scene.objects))[0]  # (N_I, objects)
            named = cover[:, target] > 0.25
            other = (np.delete(cover, target, axis=1) > 0.25).any(axis=1) & ~named
            v = views.setdefault((it.scene.name, it.view), {"att": {}, "tokens": {}})
            v["att"][target] = att
            v["tokens"].update({k: cover[:, k] > 0.25 for k in range(cover.shape[1]) if (cover[:, k] > 0.25).any()})
            if not named.any():
                continue
            on_named.append(float(att[named].sum()))
            on_other.append(float(att[other].sum()))
            area_named.append(float(named.mean()))
            area_other.append(float(other.mean()))
    finally:
        for r in renderers.values():
            r.close()
    ratio = np.asarray(on_named) / np.maximum(np.asarray(area_named), 1e-9)
    paired = [
        float(v["att"][k][mask].sum() - np.mean([a[mask].sum() for j, a in v["att"].items() if j != k]))
        for v in views.values()
        for k, mask in v["tokens"].items()
        if k in v["att"] and len(v["att"]) > 1
    ]
    return {
        "paired_objects": len(paired),
        "paired_difference_mean": float(np.mean(paired)),
        "paired_difference_sd": float(np.std(paired)),
        "paired_difference_positive": float(np.mean(np.asarray(paired) > 0)),
        "pairs": len(on_named),
        "attention_on_named_object": float(np.mean(on_named)),
        "named_object_share_of_tokens": float(np.mean(area_named)),
        "attention_on_other_objects": float(np.mean(on_other)),
        "other_objects_share_of_tokens": float(np.mean(area_other)),
        "named_attention_over_uniform": float(np.mean(ratio)),
    }


def main(out: str, *runs: str) -> None:
    from object_heading import measure_named  # the sibling script (its folder is on sys.path)

    measure_named(out, runs, attention_stats, "RUN/policy")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(*sys.argv[1:])
