# Hand-run diagnostic of 2026-12-18 (issue 16): not part of the package.
# usage: python grounding_synthetic.py cat|catcol|tiedcol STEPS BATCH LR
"""Synthetic grounding: can the tiny Qwen2.5-VL LM answer 'where is X?' from 25 visual tokens
whose features are a category embedding (+ optionally a column embedding)?"""
import sys, time, json
import numpy as np, torch
from aqf.model.configuration_backbone import BackboneConfig
from aqf.model.backbone import build_tiny
from aqf.model.tokenizer import token_ids

variant = sys.argv[1]  # cat | catcol
steps = int(sys.argv[2]); batch = int(sys.argv[3]); lr = float(sys.argv[4])
seed = 0
torch.manual_seed(seed); rng = np.random.default_rng(seed)
bb = build_tiny(BackboneConfig(), seed)
model, tok = bb.model, bb.tokenizer
ids = token_ids(tok)
NC = 10; G = 5
cats = ["fridge","sofa","chair","table","door","bed","plant","tv","sink","toilet"]
ans_words = ["left", "ahead", "right", "not visible"]
def enc(s): return tok(s, add_special_tokens=False)["input_ids"]
q_ids = [enc(f"where is the {c}?") for c in cats]
a_ids = [enc(" " + a) for a in ans_words]
a_first = [a[0] for a in a_ids]
print("answer first ids", a_first, [len(a) for a in a_ids], "q lens", [len(q) for q in q_ids])
H = model.config.text_config.hidden_size
cat_emb = torch.nn.Parameter(torch.randn(NC + 1, H) * 0.02)  # NC = background
col_emb = torch.nn.Parameter(torch.randn(G, H) * 0.02)
def sample():
    grid = np.full((G, G), NC)
    k = rng.integers(1, 4)
    cs = rng.choice(NC, k, replace=False)
    cols = {}
    for c in cs:
        w = rng.integers(1, 3); c0 = rng.integers(0, G - w + 1); r0 = rng.integers(0, G - 1)
        grid[r0:r0 + 2, c0:c0 + w] = c
    present = {c: np.where(grid == c)[1] for c in range(NC) if (grid == c).any()}
    if rng.random() < 0.8 and present:
        qc = rng.choice(list(present))
        m = present[qc].mean()
        a = 0 if m < 1.5 else (2 if m > 2.5 else 1)
    else:
        qc = rng.choice([c for c in range(NC) if c not in present]); a = 3
    return grid, qc, a
def make(n):
    data = [sample() for _ in range(n)]
    return data
def batchify(data):
    seqs, labels, feats = [], [], []
    for grid, qc, a in data:
        s = [ids.vision_start] + [ids.image] * 25 + [ids.vision_end] + q_ids[qc] + a_ids[a]
        l = [-100] * (len(s) - len(a_ids[a])) + a_ids[a]
        seqs.append(s); labels.append(l); feats.append(grid.reshape(-1))
    L = max(map(len, seqs))
    inp = torch.full((len(seqs), L), ids.pad); lab = torch.full((len(seqs), L), -100); att = torch.zeros((len(seqs), L), dtype=torch.long)
    for i, (s, l) in enumerate(zip(seqs, labels)):
        inp[i, :len(s)] = torch.tensor(s); lab[i, :len(l)] = torch.tensor(l); att[i, :len(s)] = 1
    return inp, lab, att, torch.tensor(np.array(feats))
grid_thw = torch.tensor([[1, 2 * G, 2 * G]])
def forward(inp, lab, att, feats):
    emb = model.get_input_embeddings()(inp)
    if variant.startswith("tied"):
        noun = torch.tensor([enc(" " + c)[0] for c in cats] + [ids.pad])
        f = model.get_input_embeddings()(noun)[feats] * (1.0 if variant != "tiedonly" else 1.0) + cat_emb[feats]
    else:
        f = cat_emb[feats]
    if variant in ("catcol", "tiedcol"):
        f = f + col_emb[torch.arange(25) % G][None]
    mask = inp == ids.image
    emb = emb.clone(); emb[mask] = f.reshape(-1, H)
    pos, _ = model.model.get_rope_index(inp, (inp == ids.image).int(), grid_thw.repeat(inp.shape[0], 1), None, attention_mask=att)
    return model(inputs_embeds=emb, attention_mask=att, position_ids=pos, labels=lab)
test = make(512)
params = list(model.model.language_model.parameters()) + [cat_emb, col_emb]
opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1, (s + 1) / (0.05 * steps)) * 0.5 * (1 + np.cos(np.pi * s / steps)))
model.train(); t0 = time.time()
def evaluate():
    model.eval(); right = 0; per = np.zeros((4, 2))
    with torch.no_grad():
        for s in range(0, len(test), 64):
            part = test[s:s + 64]; inp, lab, att, f = batchify(part)
            logits = forward(inp, lab, att, f).logits
            for i, (_, _, a) in enumerate(part):
                p = int((lab[i] != -100).nonzero()[0]) - 1
                pred = int(torch.argmax(logits[i, p, a_first]))
                right += pred == a; per[a, 0] += pred == a; per[a, 1] += 1
    model.train(); return right / len(test), (per[:, 0] / per[:, 1]).round(2).tolist()
maj = max(np.bincount([a for *_, a in test])) / len(test)
for step in range(steps):
    inp, lab, att, f = batchify(make(batch))
    loss = forward(inp, lab, att, f).loss
    opt.zero_grad(); loss.backward(); torch.nn.utils.clip_grad_norm_(params, 1.0); opt.step(); sched.step()
    if (step + 1) % max(1, steps // 8) == 0:
        acc, per = evaluate()
        print(f"{variant} step {step+1} loss {loss.item():.3f} acc {acc:.3f} per {per} maj {maj:.3f} {time.time()-t0:.0f}s", flush=True)
