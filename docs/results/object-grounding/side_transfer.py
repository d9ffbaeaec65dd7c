"""Does reading the target's side from the frame carry over to the probe's rooms? (issue 17)

The object-grounding probe says "move towards the fridge" in a room of 3-4 objects in a row, 5-6 m
ahead. The training data's ``move_towards`` rows name the side in every instruction ("... on the
left"), so no policy has had to find the object in the frame. This script asks whether the frozen
features a policy reads (the vision tower's tokens and the hidden-layer instruction states, the
policy's own parse_pack) hold the side where the words do not name it, on the data's frames and on
the probe's:

1. the data's ``move_towards`` rows with the side stripped from the words ("move towards the
   fridge"), labelled by the side word the labeler wrote (its 15-degree rule on the target's
   bearing); the probe's ``object_grounding`` items, labelled by the same rule
   (:func:`aqf.eval.probes.target_side`);
2. three readouts trained with cross-entropy on the training rows and scored on the held-out rows
   and on the probe items (per domain):
   - ``interface_ce``: a copy of the policy's interface + a linear layer, fine-tuned (the
     interface's equations, asked for the side directly);
   - ``policy_z_linear``: a logistic regression on the trained policy's own frozen ``z``;
   - ``tokens_mlp``: an MLP on the tower's tokens in grid order with the category one-hot (no
     interface at all);
3. how far and how large the named targets are in the two sets.

    python docs/results/object-grounding/side_transfer.py POLICY_DIR TRAIN_SPLIT VAL_SPLIT OUT.json
    python docs/results/object-grounding/side_transfer.py --backbone BACKBONE_DIR [--set KEY=VALUE ...] \
        - TRAIN_SPLIT VAL_SPLIT OUT.json

The second form reads a backbone folder under the study preset (``--set`` overrides, e.g. a
larger ``backbone.max_pixels``) with a freshly initialised interface of the preset's seed (a study
policy's starting point), so that ``policy_z_linear`` reads an untrained interface's ``z``.
"""

from __future__ import annotations

import argparse
import copy
import json
import re
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

SIDES = ["left", "straight", "right"]
SIDE_PHRASE = re.compile(r" (on the left|on the right|ahead)$")
WORD_SIDE = {"on the left": "left", "on the right": "right", "ahead": "straight"}


def data_rows(split: str) -> tuple[list[dict], list[int], list[float]]:
    """The split's ``move_towards`` rows whose words end in a side phrase, the phrase stripped;
    their side classes and the named target's distance (the nearest visible instance of the category
    on the named side, where the row lists one)."""
    from datasets import load_from_disk

    d = load_from_disk(split)
    meta = d.select_columns(["template", "instruction", "object_category", "visible_objects"])
    keep, y, dist = [], [], []
    for i, r in enumerate(meta):
        m = SIDE_PHRASE.search(r["instruction"]) if r["template"] == "move_towards" else None
        if m is None:
            continue
        keep.append(i)
        y.append(SIDES.index(WORD_SIDE[m.group(1)]))
        seen = [o["distance"] for o in r["visible_objects"] if o["category"] == r["object_category"]]
        dist.append(float(min(seen)) if seen else float("nan"))
    rows = d.select(keep)
    stripped = [SIDE_PHRASE.sub("", t) for t in rows["instruction"]]
    rows = rows.remove_columns("instruction").add_column("instruction", stripped)
    return rows, y, dist


def probe_rows(cfg, template_row: dict, scene_seeds: list[int] | None = None):
    """The probe's ``object_grounding`` items (of ``scene_seeds``, default the preset's) as a table
    the policy dataset reads, their side classes, domains and target distances."""
    from datasets import Dataset
    from PIL import Image

    from aqf.eval.probes import ProbeRenderer, probe_items, target_object, target_side

    pc = cfg.eval.probes
    pc.families = ["object_grounding"]
    if scene_seeds:
        pc.scene_seeds = list(scene_seeds)
    items = [it for it in probe_items(pc, cfg.sim.robot.radius, cfg.data.motion) if it.family == "object_grounding"]
    with ProbeRenderer(cfg.sim, cfg.seed) as renderer:  # the probe's own frames and noise seeds
        frames = [renderer.frame(it) for it in items]
    recs, y, dom, dist = [], [], [], []
    for it, f in zip(items, frames):
        obj = target_object(it)
        recs.append({**template_row, "image": Image.fromarray(f), "task": it.task, "instruction": it.instruction})
        y.append(SIDES.index(target_side(it.pose, obj, cfg.data.motion)))
        dom.append(it.scene.domain)
        dist.append(float(np.hypot(obj.center[0] - it.pose.x, obj.center[1] - it.pose.y)))
    return Dataset.from_list(recs), y, dom, dist


def zs(iface, cache, layer: int) -> torch.Tensor:
    with torch.no_grad():
        iface.eval()
        return torch.cat(
            [iface(cache.pack(list(range(s, min(s + 64, len(cache)))), layer)).z for s in range(0, len(cache), 64)]
        )


def interface_ce(iface0, caches, ys, layer, steps, lr, seed) -> dict:
    iface = copy.deepcopy(iface0)
    for p in iface.parameters():
        p.requires_grad_(True)
    clf = torch.nn.Linear(iface.cfg.d_model, 3)
    params = list(iface.parameters()) + list(clf.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    rng = np.random.default_rng(seed)
    (ctr, cva, cpr), (ytr, yva, ypr) = caches, ys
    curve = []
    for step in range(1, steps + 1):
        iface.train()
        b = rng.choice(len(ctr), size=64, replace=False).tolist()
        loss = torch.nn.functional.cross_entropy(clf(iface(ctr.pack(b, layer)).z), ytr[b])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if step % 250 == 0 or step == steps:
            with torch.no_grad():
                logits = [clf(zs(iface, c, layer)) for c in (cva, cpr)]  # the last ones are returned
            va, pr = (float((lg.argmax(-1) == y).float().mean()) for lg, y in zip(logits, (yva, ypr)))
            curve.append({"step": step, "val": va, "probe": pr, "loss": float(loss.detach())})
            print(f"  interface ce {step}: val {va:.3f} probe {pr:.3f}", flush=True)
    return {"curve": curve, "logits": logits}


def logistic(xtr, ytr, xs, seed, l2=1e-3) -> list[torch.Tensor]:
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-5
    torch.manual_seed(seed)
    lin = torch.nn.Linear(xtr.shape[1], 3)
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=500, line_search_fn="strong_wolfe")
    a = (xtr - mu) / sd

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(lin(a), ytr) + l2 * lin.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return [lin((x - mu) / sd) for x in xs]


def grid_features(cache, cats: list[str], vocab: list[str]) -> torch.Tensor:
    """The tower's tokens in grid order (every frame has the same grid here) with the category one-hot."""
    n = int(cache.image_mask.sum(1).max())
    tok = cache.image_tokens[:, :n].flatten(1)
    onehot = torch.zeros(len(cats), len(vocab))
    onehot[torch.arange(len(cats)), torch.tensor([vocab.index(c) for c in cats])] = 1.0
    return torch.cat([tok, onehot * tok.std() * 4], 1)


def tokens_mlp(xtr, ytr, xs, seed, epochs=300) -> list[torch.Tensor]:
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-5
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(xtr.shape[1], 128), torch.nn.GELU(), torch.nn.Linear(128, 3))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-2)
    a = (xtr - mu) / sd
    for _ in range(epochs):
        loss = torch.nn.functional.cross_entropy(net(a), ytr)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return [net((x - mu) / sd) for x in xs]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("policy")
    ap.add_argument("train")
    ap.add_argument("val")
    ap.add_argument("out")
    ap.add_argument("--ce-steps", type=int, default=1500)
    ap.add_argument("--backbone", help="a backbone folder instead of a policy (POLICY_DIR is then '-')")
    ap.add_argument("--set", action="append", default=[], help="a study-preset override (with --backbone)")
    ap.add_argument(
        "--probe-scene-seeds",
        default="",
        help="comma-separated probe scene seeds instead of the preset's (more items, narrower intervals)",
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    from aqf.eval.evaluate import load_for_eval
    from aqf.eval.metrics import rate
    from aqf.train.feature_probe import cache_features

    t0 = time.time()
    torch.manual_seed(0)
    if args.backbone:
        from aqf.config import load_config
        from aqf.model.backbone import backbone_from_config
        from aqf.model.modeling_vla import NavVLA

        cfg = load_config("study", [f"backbone.source={args.backbone}", *args.set])
        bb = backbone_from_config(cfg.backbone, seed=cfg.seed)
        torch.manual_seed(cfg.seed)  # the interface a study policy of this seed starts from
        model = NavVLA(bb, cfg.policy, "action_update_blocked", cfg.backbone, seed=cfg.seed)
    else:
        lp, cfg = load_for_eval(args.policy, None, [], "cpu")
        model = lp.model
    layer = model.backbone_cfg.hidden_layer
    tr, ytr, dtr = data_rows(args.train)
    va, yva, dva = data_rows(args.val)
    seeds = [int(x) for x in args.probe_scene_seeds.split(",") if x.strip()]
    pr, ypr, dom, dpr = probe_rows(cfg, {k: v for k, v in va[0].items()}, seeds)
    print(f"rows: train {len(tr)}, val {len(va)}, probe {len(pr)}", flush=True)
    caches = [cache_features(model, t, [layer], show_progress=False) for t in (tr, va, pr)]
    print(f"features cached in {time.time() - t0:.0f} s", flush=True)
    Y = [torch.tensor(v) for v in (ytr, yva, ypr)]
    vocab = sorted(set(tr["object_category"]) | set(pr["object_category"]) | {i.split()[-1] for i in pr["instruction"]})
    cats = [list(tr["object_category"]), list(va["object_category"]), [i.split()[-1] for i in pr["instruction"]]]
    majority = Counter(ytr).most_common(1)[0][0]

    bins = [("under_2m", 0.0, 2.0), ("2_to_4m", 2.0, 4.0), ("over_4m", 4.0, 99.0)]

    def by_distance(hits: list[bool], dist: list[float]) -> dict:
        out = {}
        for name, lo, hi in bins:
            h = [x for x, d in zip(hits, dist) if lo <= d < hi]
            if h:
                out[name] = rate(sum(h), len(h)).as_dict()
        return out

    def scored(logits_va, logits_pr) -> dict:
        hits_va = (logits_va.argmax(-1) == Y[1]).tolist()
        hv = sum(hits_va)
        hp = (logits_pr.argmax(-1) == Y[2]).tolist()
        return {
            "val": rate(hv, len(yva)).as_dict(),
            "val_by_target_distance": by_distance(hits_va, dva),
            "probe_by_target_distance": by_distance(hp, dpr),
            "probe": rate(sum(hp), len(hp)).as_dict(),
            "probe_by_domain": {
                d: rate(sum(h for h, x in zip(hp, dom) if x == d), dom.count(d)).as_dict() for d in sorted(set(dom))
            },
        }

    res = {
        "policy": args.policy,
        "backbone": args.backbone,
        "overrides": args.set,
        "image_tokens_per_frame": int(caches[0].image_mask.sum(1).max()),
        "hidden_layer": layer,
        "probe_scene_seeds": list(cfg.eval.probes.scene_seeds),
        "rows": {"train": len(tr), "val": len(va), "probe": len(pr)},
        "side_counts": {
            k: dict(Counter(SIDES[i] for i in v)) for k, v in zip(("train", "val", "probe"), (ytr, yva, ypr))
        },
        "majority_side": SIDES[majority],
        "majority_baseline": {
            "val": float(np.mean(np.asarray(yva) == majority)),
            "probe": float(np.mean(np.asarray(ypr) == majority)),
        },
        "target_distance_m": {
            k: {q: float(np.nanpercentile(v, p)) for q, p in (("p10", 10), ("median", 50), ("p90", 90))}
            for k, v in (("train", dtr), ("val", dva), ("probe", dpr))
        },
        "train_rows_target_beyond_4m": float(np.nanmean(np.asarray(dtr) > 4.0)),
        "majority_baseline_by_target_distance": {
            k: {
                name: float(np.mean([y == majority for y, d in zip(ys, ds) if lo <= d < hi]))
                for name, lo, hi in bins
                if any(lo <= d < hi for d in ds)
            }
            for k, ys, ds in (("val", yva, dva), ("probe", ypr, dpr))
        },
        "readouts": {},
    }
    print(json.dumps({k: v for k, v in res.items() if k != "readouts"}, indent=1), flush=True)
    z = [zs(model.interface, c, layer) for c in caches]
    res["readouts"]["policy_z_linear"] = scored(*logistic(z[0], Y[0], z[1:], 0))
    print("policy_z_linear", res["readouts"]["policy_z_linear"], flush=True)
    g = [grid_features(c, k, vocab) for c, k in zip(caches, cats)]
    res["readouts"]["tokens_mlp"] = scored(*tokens_mlp(g[0], Y[0], g[1:], 0))
    print("tokens_mlp", res["readouts"]["tokens_mlp"], flush=True)
    tp = cfg.train.policy
    ce = interface_ce(model.interface, caches, Y, layer, args.ce_steps, tp.lr * tp.action_lr_scale, 0)
    res["readouts"]["interface_ce"] = {
        **scored(*ce["logits"]),
        # one checkpoint's probe score moves by several points: the mean over the checkpoints too
        "probe_mean_over_checkpoints": float(np.mean([c["probe"] for c in ce["curve"]])),
        "curve": ce["curve"],
    }
    print("interface_ce", {k: v for k, v in res["readouts"]["interface_ce"].items() if k != "curve"}, flush=True)
    res["seconds"] = time.time() - t0
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
