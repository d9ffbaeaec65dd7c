"""Diagnostic: can the tiny Qwen2.5-VL vision tower (140x140, 25 tokens) read the label direction
from the frame given the goal category? A category query attends over the 25 merged visual tokens
(+ learned position embedding) -> MLP -> direction. Variants: frozen study tower, fine-tuned study
tower, fresh tower, small CNN."""
import sys, time, json, numpy as np, torch, torch.nn as nn
from datasets import load_from_disk
torch.manual_seed(0); np.random.seed(0)
variant = sys.argv[1]; steps = int(sys.argv[2]); lr_vis = float(sys.argv[3]) if len(sys.argv) > 3 else 1e-3
target = sys.argv[4] if len(sys.argv) > 4 else "direction"
R = sys.argv[5] if len(sys.argv) > 5 else "runs/backbone-study"   # the study run folder (data/, vl/backbone)
from aqf.model.backbone import load_backbone
from aqf.config import load_config
bb = load_backbone(f"{R}/vl/backbone", load_config("study").backbone)
proc = bb.processor.image_processor
DIRS = ["left", "right", "straight", "stop", "back"]
def prep(split):
    d = load_from_disk(f"{R}/data/{split}")
    imgs = [np.asarray(im.convert("RGB")) for im in d["image"]]
    out = proc(images=imgs, return_tensors="pt")
    pv = out["pixel_values"].reshape(len(imgs), -1, out["pixel_values"].shape[-1])
    small = torch.from_numpy(np.stack([np.asarray(im.convert("RGB").resize((140, 140))) for im in d["image"]])).permute(0, 3, 1, 2).float() / 255
    cats = list(d["object_category"]); y = [DIRS.index(x) for x in d["direction"]]
    vis = d["visible_objects"]
    side = []
    for v, c in zip(vis, cats):
        g = [o for o in v if o["category"] == c]
        if not g: side.append(3)
        else:
            b = max(g, key=lambda o: o["pixels"])["bearing"]
            side.append(0 if b > 0.2618 else 1 if b < -0.2618 else 2)   # left positive bearing (check)
    return pv, out["image_grid_thw"][0], small, cats, torch.tensor(y), torch.tensor(side)
t0 = time.time()
tr = prep("train"); va = prep("val"); sh = prep("shifted")
CATS = sorted(set(tr[3]) | set(va[3]) | set(sh[3]))
tr, va, sh = [t + (torch.tensor([CATS.index(x) for x in t[3]]),) for t in (tr, va, sh)]
print("prep", time.time() - t0, tr[0].shape, tr[1], flush=True)
CATS = sorted(set(tr[3]) | set(va[3]) | set(sh[3]))
def cat_ids(c): return torch.tensor([CATS.index(x) for x in c])
class Head(nn.Module):
    def __init__(self, d, n_tok=25, n_out=5):
        super().__init__()
        self.pos = nn.Parameter(torch.zeros(n_tok, d)); self.q = nn.Embedding(len(CATS), d)
        self.att = nn.MultiheadAttention(d, 4, batch_first=True); self.ln = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(2 * d, 256), nn.GELU(), nn.Linear(256, n_out))
    def forward(self, tok, c):
        tok = self.ln(tok + self.pos); q = self.q(c)[:, None]
        a, _ = self.att(q, tok, tok)
        return self.mlp(torch.cat([a[:, 0], tok.mean(1)], -1))
visual = bb.model.model.visual if hasattr(bb.model, "model") else bb.model.visual
if variant == "fresh":
    from transformers import Qwen2_5_VLForConditionalGeneration
    m = Qwen2_5_VLForConditionalGeneration(bb.model.config); visual = m.model.visual
grid = tr[1]
class CNN(nn.Module):
    def __init__(s):
        super().__init__()
        s.net = nn.Sequential(nn.Conv2d(3, 32, 5, 2, 2), nn.GELU(), nn.Conv2d(32, 64, 3, 2, 1), nn.GELU(),
                              nn.Conv2d(64, 128, 3, 2, 1), nn.GELU(), nn.Conv2d(128, 128, 3, 2, 1), nn.GELU(),
                              nn.AdaptiveAvgPool2d(5))
    def forward(s, x): return s.net(x).flatten(2).transpose(1, 2)
if variant == "cnn":
    enc = CNN(); d = 128
    def encode(idx, data): return enc(data[2][idx])
    params = [{"params": enc.parameters(), "lr": lr_vis}]
else:
    enc = visual; d = visual.merger.mlp[-1].out_features if hasattr(visual.merger, "mlp") else 256
    def encode(idx, data):
        pv = data[0][idx].reshape(-1, data[0].shape[-1])
        g = grid[None].repeat(len(idx), 1)
        o = enc(pv, grid_thw=g)
        o = o.pooler_output if hasattr(o, "pooler_output") else o
        return o.reshape(len(idx), -1, o.shape[-1])
    if variant == "frozen":
        for p in enc.parameters(): p.requires_grad_(False)
        params = []
    else:
        params = [{"params": enc.parameters(), "lr": lr_vis}]
head = Head(d, n_out=5 if target == "direction" else 4)
opt = torch.optim.AdamW(params + [{"params": head.parameters(), "lr": 1e-3}], weight_decay=0.01)
sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1, (s + 1) / 50) * 0.5 * (1 + np.cos(np.pi * s / steps)))
Y = 4 if target == "direction" else 5
def evaluate(data):
    enc.eval(); head.eval(); hits = 0
    with torch.no_grad():
        for i in range(0, len(data[4]), 64):
            idx = torch.arange(i, min(i + 64, len(data[4])))
            p = head(encode(idx, data), data[6][idx]).argmax(-1)
            hits += (p == data[Y][idx]).sum().item()
    enc.train(); head.train()
    return hits / len(data[4])
n = len(tr[4]); B = 32; t0 = time.time(); log = []
for s in range(steps):
    idx = torch.randint(0, n, (B,))
    loss = nn.functional.cross_entropy(head(encode(idx, tr), tr[6][idx]), tr[Y][idx])
    opt.zero_grad(); loss.backward(); torch.nn.utils.clip_grad_norm_(list(head.parameters()) + list(enc.parameters()), 1.0); opt.step(); sched.step()
    if (s + 1) % max(1, steps // 6) == 0:
        r = {"step": s + 1, "loss": round(loss.item(), 3), "train": evaluate((tr[0][:400], tr[1], tr[2][:400], tr[3][:400], tr[4][:400], tr[5][:400], tr[6][:400])), "val": evaluate(va), "shifted": evaluate(sh), "sec": round(time.time() - t0)}
        print(r, flush=True); log.append(r)
maj = lambda t: torch.bincount(t).max().item() / len(t)
print(json.dumps({"variant": variant, "target": target, "lr_vis": lr_vis, "majority_val": maj(va[Y]), "majority_shifted": maj(sh[Y]), "log": log}))
