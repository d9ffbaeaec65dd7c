"""Can the interfaces *as built* read the named goal's side, when asked directly? (issue 17)

The study's policies get the expert direction of ``move_towards`` rows ("move towards the tv")
right about as often as always answering "straight", while small classifiers given the goal
category and the vision tower's tokens do better (docs/results/tower-tokens). This script separates
the two things a policy needs: an interface whose equations can bind the instruction's object word
to that object's tokens, and a training signal that teaches it to.

On the features cached by ``aqf probe interface`` (OUT/cache: the frozen backbone's tower tokens and
hidden-layer-0 instruction states, exactly what the policies' interfaces read), for each interface
of the preset (the same modules, configuration and initial weights as a policy's):

1. **Cross-entropy readout** (``ce``): the interface + one linear layer from its latent ``z`` to
   left / straight / right, trained with cross-entropy on the training split's ``move_towards`` rows
   (the expert's direction), scored on the held-out split's. The interface's equations are the
   paper's; only the loss differs from a policy's: it asks for the side directly.
2. **The policy's loss, then a linear readout** (``policy_loss_then_linear``): the interface + the
   diffusion head trained with the policy's own denoising loss on *all* training rows (what a
   reference policy's action side gets; :func:`aqf.train.feature_probe.train_on_cache`), then a
   logistic regression from its frozen ``z`` to the side on the same rows: does the latent a policy
   conditions on carry the goal's side at all?

Beside them: always the majority direction, and the same rows' accuracy of the policy's medoid
direction after (2) (its open-loop ``move_towards`` agreement).

Usage: python ce_probe.py PROBE_OUT TRAIN_SPLIT VAL_SPLIT BACKBONE OUT.json [CE_STEPS] [POLICY_STEPS] [INTERFACES]
[KEY=VALUE ...] (0 steps skip a part; INTERFACES comma-separated, "" for both; then config overrides)
(PROBE_OUT: an ``aqf probe interface --out`` folder whose cache matches the two splits; BACKBONE the
backbone folder it was made with; the study preset.)
"""

from __future__ import annotations

import collections
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch
from datasets import load_from_disk
from safetensors import safe_open

from aqf.config import load_config
from aqf.eval.open_loop import open_loop_scores
from aqf.model.backbone import backbone_from_config
from aqf.model.modeling_vla import NavVLA
from aqf.train.feature_probe import load_cache, train_on_cache

DIRECTIONS = ["left", "straight", "right"]


def read_cache(path: str):
    with safe_open(path, framework="pt") as f:
        meta = json.loads((f.metadata() or {})["meta"])
    return load_cache(Path(path), meta)


SIDE_WORD = re.compile(r"\b(left|right|ahead)\b")


def goal_rows(split: str) -> tuple[list[int], torch.Tensor, torch.Tensor]:
    """Indices of the ``move_towards`` rows whose expert direction is left / straight / right, those
    directions as class ids, and whether the instruction names the side itself ("move towards the
    door on the left": the labeler's detail form, about one row in six)."""
    d = load_from_disk(split).select_columns(["template", "direction", "instruction"])
    idx = [i for i, r in enumerate(d) if r["template"] == "move_towards" and r["direction"] in DIRECTIONS]
    side = torch.tensor([bool(SIDE_WORD.search(d[i]["instruction"])) for i in idx])
    return idx, torch.tensor([DIRECTIONS.index(d[i]["direction"]) for i in idx]), side


def latents(iface, cache, idx: list[int], layer: int) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([iface(cache.pack(idx[s : s + 64], layer)).z for s in range(0, len(idx), 64)])


def accuracy(logits: torch.Tensor, y: torch.Tensor) -> float:
    return float((logits.argmax(-1) == y).float().mean())


def split_accuracy(logits: torch.Tensor, y: torch.Tensor, side: torch.Tensor) -> dict:
    """Accuracy on all rows, on the rows whose instruction names no side, and on those that do."""
    hit = (logits.argmax(-1) == y).float()
    return {"all": float(hit.mean()), "no_side_word": float(hit[~side].mean()), "side_word": float(hit[side].mean())}


def ce_readout(model, train: tuple, val: tuple, steps: int, lr: float, wd: float, seed: int, layer: int = 0) -> dict:
    """Interface + linear layer trained with cross-entropy on the side; held-out accuracy every 250
    steps. ``train``: (cache, row indices, classes); ``val``: the same and the side-word flags."""
    (cache_tr, itr, ytr), (cache_va, iva, yva, side_va) = train, val
    iface = model.interface
    clf = torch.nn.Linear(iface.cfg.d_model, 3)
    params = list(iface.parameters()) + list(clf.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=wd)
    rng = np.random.default_rng(seed)
    curve, t0 = [], time.time()
    for step in range(1, steps + 1):
        iface.train()
        b = rng.choice(len(itr), size=min(64, len(itr)), replace=False)
        loss = torch.nn.functional.cross_entropy(clf(iface(cache_tr.pack([itr[j] for j in b], layer)).z), ytr[b])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if step % 250 == 0 or step == steps:
            iface.eval()
            with torch.no_grad():
                va = accuracy(clf(latents(iface, cache_va, iva, layer)), yva)
                tr = accuracy(clf(latents(iface, cache_tr, itr[:2000], layer)), ytr[:2000])
            curve.append({"step": step, "val": va, "train": tr, "loss": loss.item()})
            print(f"  ce step {step}: val {va:.3f} train {tr:.3f}", flush=True)
    with torch.no_grad():
        final = split_accuracy(clf(latents(iface, cache_va, iva, layer)), yva, side_va)
    return {"steps": steps, "lr": lr, "batch": 64, "curve": curve, "val": final, "seconds": time.time() - t0}


def linear_readout(ztr, ytr, zva, yva, side_va: torch.Tensor, seed: int) -> dict:
    """Logistic regression on standardised frozen latents (full batch, L2 1e-3)."""
    mu, sd = ztr.mean(0), ztr.std(0) + 1e-5
    a, b = (ztr - mu) / sd, (zva - mu) / sd
    torch.manual_seed(seed)
    lin = torch.nn.Linear(a.shape[1], 3)
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=500, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(lin(a), ytr) + 1e-3 * lin.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return {"val": split_accuracy(lin(b), yva, side_va), "train": accuracy(lin(a), ytr)}


def medoid_direction(model, batches, side: torch.Tensor, seed: int) -> dict:
    """The policy's own answer on the goal rows of ``batches``: its medoid chunk's direction
    agreement with the expert's, in all and split by whether the words name the side."""
    groups = ["side_word" if f else "no_side_word" for f in side.tolist()]
    with torch.no_grad():
        scores = open_loop_scores(model, batches, seed, groups=groups)
    return {
        "all": scores["direction_agreement"],
        **{g: v["direction_agreement"] for g, v in scores["direction_agreement_by_template"].items()},
    }


PROBE_OPTIONS = {"rows": ("all", "move_towards"), "layer": None}


def probe_options(overrides) -> tuple[dict, list[str]]:
    """The script's own ``probe.KEY=VALUE`` options (``probe.rows=move_towards``: the policy's loss
    on the goal rows only; ``probe.layer=N``: a cached hidden layer other than 0), and the config
    overrides left."""
    opts, rest = {}, []
    for o in overrides:
        if not o.startswith("probe."):
            rest.append(o)
            continue
        key, _, value = o[len("probe.") :].partition("=")
        allowed = PROBE_OPTIONS.get(key, ())
        if key not in PROBE_OPTIONS or not (value.isdigit() if allowed is None else value in allowed):
            raise SystemExit(f"unknown probe option '{o}' (probe.rows=all|move_towards, probe.layer=N)")
        opts[key] = value
    return opts, rest


def main(
    probe_out, train_split, val_split, backbone, out, ce_steps=3000, policy_steps=1000, interfaces="", *overrides
) -> dict:
    torch.set_num_threads(2)
    seed = 0
    opts, overrides = probe_options(overrides)
    layer = int(opts.get("layer", 0))
    cfg = load_config("study", [f"backbone.source={backbone}", *overrides])
    tp = cfg.train.policy
    cache_tr = read_cache(f"{probe_out}/cache/train.safetensors")
    cache_va = read_cache(f"{probe_out}/cache/val.safetensors")
    itr, ytr, _ = goal_rows(train_split)
    iva, yva, side_va = goal_rows(val_split)
    majority = collections.Counter(ytr.tolist()).most_common(1)[0][0]
    res = {
        "backbone": backbone,
        "train_rows": len(itr),
        "val_rows": len(iva),
        "majority_direction": DIRECTIONS[majority],
        "majority_baseline": float((yva == majority).float().mean()),
        "val_rows_with_side_word": int(side_va.sum()),
        "majority_baseline_no_side_word": float((yva[~side_va] == majority).float().mean()),
        "hidden_layer": layer,
        "overrides": list(overrides),
        "policy_rows": opts.get("rows", "all"),
        "interfaces": {},
    }
    bb = backbone_from_config(cfg.backbone, seed=cfg.seed)
    for name in interfaces.split(",") if interfaces else ("action_qformer", "direct_fusion"):
        cfg.policy.interface = name
        entry = {}
        torch.manual_seed(cfg.seed)  # the initial interface a policy of this seed starts from
        model = NavVLA(bb, cfg.policy, "action_update_blocked", cfg.backbone, seed=cfg.seed)
        if ce_steps:
            print(f"{name}: cross-entropy readout", flush=True)
            entry["ce"] = ce_readout(
                model,
                (cache_tr, itr, ytr),
                (cache_va, iva, yva, side_va),
                ce_steps,
                tp.lr * tp.action_lr_scale,
                tp.weight_decay,
                seed,
                layer,
            )
        if policy_steps:
            torch.manual_seed(cfg.seed)
            model = NavVLA(bb, cfg.policy, "action_update_blocked", cfg.backbone, seed=cfg.seed)
            print(f"{name}: the policy's loss, {policy_steps} steps", flush=True)
            per_device, accum = tp.batch_for(name)
            rows = itr if opts.get("rows") == "move_towards" else None
            fit = train_on_cache(
                model,
                cache_tr,
                layer,
                policy_steps,
                per_device * accum,
                tp.lr * tp.action_lr_scale,
                seed,
                tp,
                rows=rows,
            )
            ztr, zva = latents(model.interface, cache_tr, itr, layer), latents(model.interface, cache_va, iva, layer)
            readout = linear_readout(ztr, ytr, zva, yva, side_va, seed)
            entry["policy_loss_then_linear"] = {"steps": policy_steps, **fit, **readout}
            entry["policy_loss_then_linear"]["policy_medoid_direction"] = medoid_direction(
                model, cache_va.batches(layer, 16, iva), side_va, seed
            )
            print(f"  {entry['policy_loss_then_linear']}", flush=True)
        res["interfaces"][name] = entry
    Path(out).write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    if len(sys.argv) < 6:
        raise SystemExit(__doc__)
    main(*sys.argv[1:6], *[int(a) for a in sys.argv[6:8]], *sys.argv[8:])
