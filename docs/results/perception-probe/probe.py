"""Diagnostic for issue 16 (docs/results/perception-probe/README.md): is the goal's place in the
frame present in (a) the pixels, (b) the vision tower's output, (c) the LM's last prompt state (where
the instruction is generated)? One-hidden-layer MLP probes, rows held out by episode.

Usage: python probe.py TRAIN_DATA SHIFTED_DATA BACKBONE_DIR OUT.json   (OMP_NUM_THREADS=1 is enough)
"""

import dataclasses
import json
import sys
import time

import numpy as np
import torch

from aqf.config import load_config
from aqf.data.store import load_dataset_dir
from aqf.data.vl_tasks import clear_objects, grounding_answer
from aqf.model.backbone import backbone_from_config, load_backbone
from aqf.model.sequence import SequenceBuilder, frame_array

torch.set_num_threads(1)
ANS = ["not visible", "left", "ahead", "right"]
CATS = None


def rows_of(path):
    t, _ = load_dataset_dir(path)
    out = []
    for i in range(len(t)):
        r = t[i]
        vis, _ = clear_objects(r)
        big = max(vis, key=lambda v: v["pixels"]) if vis else None
        out.append(
            {
                "image": r["image"],
                "task": r["task"],
                "cat": r["object_category"],
                "ans": ANS.index(grounding_answer(vis, r["object_category"])),
                "ep": r["episode_id"],
                "largest": ANS.index(grounding_answer(vis, big["category"]) if big else "not visible"),
                "visible": int(grounding_answer(vis, r["object_category"]) != "not visible"),
                "dir": r["direction"],
            }
        )
    return out


@torch.no_grad()
def feats(bb, rows, cfg, layer=-1):
    b = SequenceBuilder(bb.processor, cfg)
    model = bb.model.eval()
    pix, vis, lm = [], [], []
    for r in rows:
        img = frame_array(r["image"])
        pix.append(np.asarray(r["image"].convert("RGB").resize((12, 12))).astype(np.float32).ravel() / 255)
        e = b.encode_prompt(img, r["task"])
        grid = e.image_grid_thw
        v = model.model.get_image_features(e.pixel_values, grid)
        v = v[0] if isinstance(v, (list, tuple)) else v
        v = getattr(v, "pooler_output", v)
        v = v[0] if isinstance(v, (list, tuple)) else v
        t_, h_, w_ = [int(x) for x in grid[0]]
        m = 2
        v = v.reshape(h_ // m, w_ // m, -1).float()
        cols = torch.tensor_split(v, 3, dim=1)
        pooled = torch.cat([c.mean((0, 1)) for c in cols] + [v.mean((0, 1))])
        vis.append(pooled.numpy())
        out = model(
            input_ids=e.input_ids[None],
            attention_mask=torch.ones_like(e.input_ids)[None],
            pixel_values=e.pixel_values,
            image_grid_thw=grid,
            mm_token_type_ids=e.mm_token_type_ids[None],
            output_hidden_states=True,
        )
        lm.append(out.hidden_states[layer][0, -1].float().numpy())
    return {"pixels": np.stack(pix), "vision": np.stack(vis), "lm_last": np.stack(lm)}


def probe(Xtr, ytr, Xte, yte, seed=0, epochs=400):
    mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-6
    Xtr, Xte = (Xtr - mu) / sd, (Xte - mu) / sd
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(Xtr.shape[1], 128), torch.nn.ReLU(), torch.nn.Linear(128, int(max(ytr.max(), yte.max())) + 1)
    )
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
    X, y = torch.tensor(Xtr, dtype=torch.float32), torch.tensor(ytr)
    for _ in range(epochs):
        opt.zero_grad()
        torch.nn.functional.cross_entropy(net(X), y).backward()
        opt.step()
    with torch.no_grad():
        return float((net(torch.tensor(Xte, dtype=torch.float32)).argmax(1).numpy() == yte).mean()), float(
            (net(X).argmax(1).numpy() == ytr).mean()
        )


def onehot_cat(rows):
    cats = sorted({r["cat"] for r in rows_all})
    return np.stack([np.eye(len(cats))[cats.index(r["cat"])] for r in rows]).astype(np.float32)


data = sys.argv[1]
shifted = sys.argv[2]
trained = sys.argv[3]
rows_all = rows_of(data)
rows_sh = rows_of(shifted)
eps = sorted({r["ep"] for r in rows_all})
rng = np.random.default_rng(0)
test_eps = set(rng.choice(eps, size=len(eps) // 5, replace=False))
tr = [r for r in rows_all if r["ep"] not in test_eps]
te = [r for r in rows_all if r["ep"] in test_eps]
res = {"rows": {"train": len(tr), "heldout": len(te), "shifted": len(rows_sh)}}
cfg = load_config("tiny").backbone  # the pixel budget and prompt the tiny/study backbones were trained with
res["pixels_budget"] = [cfg.min_pixels, cfg.max_pixels]
backbones = [
    ("trained", load_backbone(trained, cfg)),
    ("random_init", backbone_from_config(dataclasses.replace(cfg, source="tiny"), seed=0)),
]
F = {}
for name, bb in backbones:
    t0 = time.time()
    F[name] = {k: feats(bb, rs, cfg) for k, rs in (("tr", tr), ("te", te), ("sh", rows_sh))}
    res.setdefault("feature_seconds", {})[name] = round(time.time() - t0, 1)


def add(rs, X):
    return np.concatenate([X, onehot_cat(rs)], 1)


for target in ("ans", "visible", "largest"):
    ytr = np.array([r[target] for r in tr])
    yte = np.array([r[target] for r in te])
    ysh = np.array([r[target] for r in rows_sh])
    maj = np.bincount(ytr).argmax()
    out = {
        "majority": {"class": int(maj), "heldout": float((yte == maj).mean()), "shifted": float((ysh == maj).mean())},
        "counts_train": np.bincount(ytr).tolist(),
    }
    for name in ("trained", "random_init"):
        for kind in ("pixels", "vision", "lm_last"):
            if name == "random_init" and kind == "pixels":
                continue
            a_te, a_tr = probe(add(tr, F[name]["tr"][kind]), ytr, add(te, F[name]["te"][kind]), yte)
            a_sh, _ = probe(add(tr, F[name]["tr"][kind]), ytr, add(rows_sh, F[name]["sh"][kind]), ysh)
            out[f"{name}/{kind}"] = {"train": round(a_tr, 3), "heldout": round(a_te, 3), "shifted": round(a_sh, 3)}
    res[target] = out
    print(target, json.dumps(out), flush=True)
json.dump(res, open(sys.argv[4] if len(sys.argv) > 4 else "/tmp/p16/probe.json", "w"), indent=1)
