# Hand-run diagnostic of 2026-12-18 (issue 16): not part of the package.
# usage: python grounding_probe.py tower|towercol|oracle STEPS BATCH LR [TOWER_DIR]
"""Real-frame grounding from cached visual tokens of a (frozen) phase-1 tower: can the tiny LM learn
'where is the X?' at batch B, with the tower's tokens as they are, with a learned column embedding
added, or with the segmentation's one-hot category per token (an oracle tower)?"""
import os, sys, time, zlib
import numpy as np, torch
from aqf.config import load_config
from aqf.model.backbone import build_tiny
from aqf.model.configuration_backbone import BackboneConfig
from aqf.model.tokenizer import token_ids
from aqf.data.vision_frames import render_vision_frames, token_coverage
from aqf.sim.objects import CATEGORIES
from aqf.train.pretrain_vision import encode_frames, VisionTowerPretrainer

variant, steps, batch, lr = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
tower_dir = sys.argv[5] if len(sys.argv) > 5 else "runs/demo/backbone/vision/backbone"
cache = f"/work/diag/cache_{os.path.basename(os.path.dirname(os.path.dirname(tower_dir)))}_{zlib.crc32(tower_dir.encode()) % 10000}.pt"
cfg = load_config("tiny")
torch.manual_seed(0); rng = np.random.default_rng(0)
HFOV = np.deg2rad(cfg.sim.camera.hfov_deg if hasattr(cfg.sim.camera, "hfov_deg") else 79.0)
BAND = np.tan(np.deg2rad(15)) / np.tan(HFOV / 2) / 2  # half-width of "ahead" as a share of image width
if os.path.exists(cache):
    d = torch.load(cache)
else:
    import dataclasses
    from aqf.model.backbone import backbone_from_config
    bb = backbone_from_config(dataclasses.replace(cfg.backbone, source=tower_dir), seed=0)
    d = {}
    for name, scenes, stream in (("train", int(os.environ.get("SCENES", 75)), 0), ("test", 10, 1)):
        t0 = time.time()
        fr = render_vision_frames(cfg.sim, "train", scenes, 40, 0, stream)
        pv, grid = encode_frames(bb, fr)
        tower = VisionTowerPretrainer(bb.model.model.visual, len(CATEGORIES), 1.0).eval()
        with torch.no_grad():
            toks = torch.cat([tower.tokens(pv[i:i+128].float(), grid[None].repeat(len(pv[i:i+128]), 1)) for i in range(0, len(pv), 128)])
        cov = token_coverage(fr.categories, (int(grid[1]) // 2, int(grid[2]) // 2))
        d[name] = dict(tokens=toks.half(), cov=torch.from_numpy(cov).half(), cats=torch.from_numpy(fr.categories.astype(np.int64)))
        print(name, len(fr), "frames", f"{time.time()-t0:.0f}s", flush=True)
    torch.save(d, cache)
NC = len(CATEGORIES)
def questions(part):
    """every (frame, category, answer) with the category's pixel share >= 1.5% (answer from its centroid), plus one absent category per frame"""
    out = []
    cats = part["cats"].numpy(); W = cats.shape[2]
    for i in range(len(cats)):
        m = cats[i]; present = []
        for c in range(NC):
            ys, xs = np.nonzero(m == c)
            if len(xs) >= 0.015 * m.size:
                x = (xs.mean() + 0.5) / W - 0.5
                out.append((i, c, 1 if abs(x) <= BAND else (0 if x < 0 else 2))); present.append(c)
        absent = [c for c in range(NC) if not (m == c).any()]
        if absent:
            out.append((i, int(rng.choice(absent)), 3))
    return out
qtrain, qtest = questions(d["train"]), questions(d["test"])
print("questions", len(qtrain), len(qtest), "test answers", np.bincount([a for *_, a in qtest]), flush=True)
bb = build_tiny(BackboneConfig(), 0); model, tok = bb.model, bb.tokenizer; ids = token_ids(tok)
H = model.config.text_config.hidden_size
def enc(s): return tok(s, add_special_tokens=False)["input_ids"]
q_ids = [enc(f"where is the {c}?") for c in CATEGORIES]
ans = ["left", "ahead", "right", "not visible"]; a_ids = [enc(" " + a) for a in ans]; a_first = [a[0] for a in a_ids]
col_emb = torch.nn.Parameter(torch.zeros(5, H)); oh = torch.nn.Linear(NC, H)
G = 5; grid_thw = torch.tensor([[1, 10, 10]])
def feats(part, idx):
    if variant == "oracle":
        return oh(part["cov"][idx].float())
    f = part["tokens"][idx].float()
    if variant == "towercol":
        f = f + col_emb[torch.arange(25) % G][None]
    return f
def forward(part, items):
    seqs = [[ids.vision_start] + [ids.image] * 25 + [ids.vision_end] + q_ids[c] + a_ids[a] for _, c, a in items]
    L = max(map(len, seqs)); B = len(seqs)
    inp = torch.full((B, L), ids.pad); lab = torch.full((B, L), -100); att = torch.zeros((B, L), dtype=torch.long)
    for i, ((_, c, a), s) in enumerate(zip(items, seqs)):
        inp[i, :len(s)] = torch.tensor(s); att[i, :len(s)] = 1; lab[i, len(s) - len(a_ids[a]):len(s)] = torch.tensor(a_ids[a])
    emb = model.get_input_embeddings()(inp).clone()
    emb[inp == ids.image] = feats(part, torch.tensor([i for i, _, _ in items])).reshape(-1, H)
    pos, _ = model.model.get_rope_index(inp, (inp == ids.image).int(), grid_thw.repeat(B, 1), None, attention_mask=att)
    return model(inputs_embeds=emb, attention_mask=att, position_ids=pos, labels=lab), lab
def evaluate():
    model.eval(); per = np.zeros((4, 2))
    with torch.no_grad():
        for s in range(0, len(qtest), 64):
            items = qtest[s:s+64]; out, lab = forward(d["test"], items)
            for i, (_, _, a) in enumerate(items):
                p = int((lab[i] != -100).nonzero()[0]) - 1
                pr = int(torch.argmax(out.logits[i, p, a_first])); per[a, 0] += pr == a; per[a, 1] += 1
    model.train(); return per[:, 0].sum() / per[:, 1].sum(), (per[:, 0] / np.maximum(1, per[:, 1])).round(2).tolist()
maj = np.bincount([a for *_, a in qtest]).max() / len(qtest)
params = list(model.model.language_model.parameters()) + [col_emb] + list(oh.parameters())
opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1, (s + 1) / (0.05 * steps)) * 0.5 * (1 + np.cos(np.pi * s / steps)))
model.train(); t0 = time.time()
for step in range(steps):
    items = [qtrain[j] for j in rng.integers(0, len(qtrain), batch)]
    out, _ = forward(d["train"], items)
    opt.zero_grad(); out.loss.backward(); torch.nn.utils.clip_grad_norm_(params, 1.0); opt.step(); sched.step()
    if (step + 1) % max(1, steps // 8) == 0:
        acc, per = evaluate()
        print(f"{variant} b{batch} step {step+1} loss {out.loss.item():.3f} acc {acc:.3f} per(l,a,r,nv) {per} maj {maj:.3f} {time.time()-t0:.0f}s", flush=True)
