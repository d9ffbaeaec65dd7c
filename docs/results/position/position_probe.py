"""Can the image tokens say *where* an object is? (issue 17: object instructions fail)

Two diagnostics on the vision tower's merged tokens cached by ``aqf probe interface`` (OUT/cache):

1. **Where a token sits**: a linear probe from one token's content to its column (and row) in the
   merged grid, trained on the training rows' tokens, scored on the held-out rows' (chance 1/grid).
2. **Where the named goal is** (``move_towards`` rows, the expert's direction left / straight /
   right): three small classifiers trained with cross-entropy on the training rows, given the goal
   category (one-hot) and the frame's tokens — attention from the category to the tokens with and
   without the attended tokens' grid positions, and an MLP on the tokens in grid order — and the
   rule "the goal's true bearing in the frame" (thresholds fitted on the training rows) as the
   ceiling of what the frame can say. Beside them: always the majority direction.

Usage: python position_probe.py PROBE_OUT TRAIN_SPLIT VAL_SPLIT OUT.json
(PROBE_OUT: an ``aqf probe interface --out`` folder whose cache matches the two splits.)
"""

from __future__ import annotations

import ast
import collections
import json
import sys

import numpy as np
import torch
from datasets import load_from_disk
from safetensors import safe_open

DIRECTIONS = ["left", "straight", "right"]


def tokens(cache: str) -> tuple[torch.Tensor, torch.Tensor | None]:
    with safe_open(cache, framework="pt") as f:
        keys = set(f.keys())
        grid = f.get_tensor("image_grid") if "image_grid" in keys else None
        return f.get_tensor("image_tokens").float(), grid


def rows(split: str) -> list[dict]:
    d = load_from_disk(split).select_columns(["template", "direction", "object_category", "visible_objects"])
    out = []
    for x in d:
        vo = x["visible_objects"]
        vo = ast.literal_eval(vo) if isinstance(vo, str) else (vo or [])
        goal = [o for o in vo if o["category"] == x["object_category"]]
        out.append({**x, "visible_objects": vo, "goal_bearing": goal[0]["bearing"] if goal else None})
    return out


def is_goal_row(r: dict) -> bool:
    """A ``move_towards`` row whose expert direction is one of :data:`DIRECTIONS`."""
    return r["template"] == "move_towards" and r["direction"] in DIRECTIONS


def grid_positions(rows_: int, cols: int) -> torch.Tensor:
    """(rows_ * cols, 2) normalised (row, column) centres of a row-major token grid."""
    k = torch.arange(rows_ * cols)
    return torch.stack([(k // cols + 0.5) / rows_, (k % cols + 0.5) / cols], -1)


def fit(model, x_train, y_train, epochs: int, seed: int) -> None:
    torch.manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), 3e-3, weight_decay=1e-2)
    g = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        i = torch.randint(len(y_train), (128,), generator=g)
        loss = torch.nn.functional.cross_entropy(model(*[x[i] for x in x_train]), y_train[i])
        opt.zero_grad()
        loss.backward()
        opt.step()


def accuracy(model, x, y) -> float:
    with torch.no_grad():
        return float((model(*x).argmax(-1) == y).float().mean())


def token_place_probe(train: torch.Tensor, val: torch.Tensor, cols: int, seed: int) -> dict:
    n, d = train.shape[1:]
    k = torch.arange(n)
    out = {"grid_columns": cols, "tokens_per_frame": n}
    for name, lab in (("column", k % cols), ("row", k // cols)):
        classes = int(lab.max()) + 1
        lin = torch.nn.Linear(d, classes)
        xt, yt = train.reshape(-1, d), lab.repeat(len(train))
        torch.manual_seed(seed)
        opt = torch.optim.Adam(lin.parameters(), 1e-2, weight_decay=1e-4)
        g = torch.Generator().manual_seed(seed)
        for _ in range(300):
            i = torch.randint(len(xt), (4096,), generator=g)
            loss = torch.nn.functional.cross_entropy(lin(xt[i]), yt[i])
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            acc = float((lin(val.reshape(-1, d)).argmax(-1) == lab.repeat(len(val))).float().mean())
        out[name] = {"accuracy": acc, "chance": 1.0 / classes}
    return out


class CategoryAttention(torch.nn.Module):
    """softmax over tokens of key(token) . embed(category); reads the attended content and, with
    ``positions``, the attended grid position."""

    def __init__(self, d: int, categories: int, pos: torch.Tensor | None) -> None:
        super().__init__()
        self.pos = pos
        self.cat = torch.nn.Embedding(categories, 64)
        self.key, self.val = torch.nn.Linear(d, 64), torch.nn.Linear(d, 32)
        self.out = torch.nn.Sequential(torch.nn.Linear(32 + 2 + 64, 64), torch.nn.ReLU(), torch.nn.Linear(64, 3))

    def forward(self, x, c):
        w = torch.softmax((self.key(x) @ self.cat(c).unsqueeze(-1)).squeeze(-1) / 8, -1)
        v = (w.unsqueeze(-1) * self.val(x)).sum(1)
        p = w @ self.pos if self.pos is not None else torch.zeros(len(x), 2)
        return self.out(torch.cat([v, p, self.cat(c)], -1))


class OrderedTokens(torch.nn.Module):
    """An MLP on the tokens in grid order (position given by the order) and the category."""

    def __init__(self, d: int, n: int, categories: int) -> None:
        super().__init__()
        self.cat, self.red = torch.nn.Embedding(categories, 32), torch.nn.Linear(d, 16)
        self.out = torch.nn.Sequential(torch.nn.Linear(16 * n + 32, 128), torch.nn.ReLU(), torch.nn.Linear(128, 3))

    def forward(self, x, c):
        return self.out(torch.cat([self.red(x).flatten(1), self.cat(c)], -1))


def goal_side_readers(a, ca, ya, b, cb, yb, pos: torch.Tensor, categories: int, seed: int = 0) -> dict:
    """The three goal-side classifiers, each trained on tokens ``a`` (N, T, D), goal categories
    ``ca`` and directions ``ya`` from three initialisations, scored on ``(b, cb, yb)``; ``pos``
    (T, 2) the tokens' grid places."""
    builders = {
        "attention_with_positions": lambda: CategoryAttention(a.shape[-1], categories, pos),
        "attention_without_positions": lambda: CategoryAttention(a.shape[-1], categories, None),
        "mlp_on_tokens_in_grid_order": lambda: OrderedTokens(a.shape[-1], a.shape[1], categories),
    }
    out = {}
    for name, build in builders.items():
        val, train = [], []
        for s in (seed, seed + 1, seed + 2):  # three initialisations and batch orders
            torch.manual_seed(s)
            m = build()
            fit(m, [a, ca], ya, 1500, s)
            val.append(accuracy(m, [b, cb], yb))
            train.append(accuracy(m, [a, ca], ya))
        out[name] = {"val_per_seed": val, "val_mean": float(np.mean(val)), "train_per_seed": train}
    return out


def write_result(res: dict, out: str) -> dict:
    with open(out, "w") as f:
        json.dump(res, f, indent=2)
    print(json.dumps(res, indent=2))
    return res


def main(probe_out: str, train_split: str, val_split: str, out: str, seed: int = 0) -> dict:
    xtr, grid = tokens(f"{probe_out}/cache/train.safetensors")
    xva, _ = tokens(f"{probe_out}/cache/val.safetensors")
    n = xtr.shape[1]
    rows_, cols = (int(grid[0, 0]), int(grid[0, 1])) if grid is not None else (int(n**0.5), int(n**0.5))
    if grid is not None and not bool((grid == grid[0]).all()):
        raise SystemExit("frames of different token grids: this diagnostic assumes one camera size")
    mu, sd = xtr.mean((0, 1)), xtr.std((0, 1)) + 1e-5
    xtr, xva = (xtr - mu) / sd, (xva - mu) / sd
    res = {"place_of_a_token": token_place_probe(xtr, xva, cols, seed)}
    rtr, rva = rows(train_split), rows(val_split)
    if len(rtr) != len(xtr) or len(rva) != len(xva):
        raise SystemExit("the cache does not match the splits (row counts differ)")
    cats = sorted({r["object_category"] for r in rtr if r["template"] == "move_towards"})

    def select(x, rs):
        idx = [i for i, r in enumerate(rs) if is_goal_row(r)]
        return (
            x[idx],
            torch.tensor([cats.index(rs[i]["object_category"]) for i in idx]),
            torch.tensor([DIRECTIONS.index(rs[i]["direction"]) for i in idx]),
            [rs[i] for i in idx],
        )

    a, ca, ya, ra = select(xtr, rtr)
    b, cb, yb, rb = select(xva, rva)
    majority = collections.Counter(ya.tolist()).most_common(1)[0][0]
    pos = grid_positions(rows_, cols)
    goal = {
        "train_rows": len(ya),
        "val_rows": len(yb),
        "majority_direction": DIRECTIONS[majority],
        "majority_baseline": float((yb == majority).float().mean()),
    }
    goal.update(goal_side_readers(a, ca, ya, b, cb, yb, pos, len(cats), seed))

    def bearing_rule(t):
        return lambda be: 0 if be > t else (2 if be < -t else 1)

    ts = np.linspace(0.02, 0.6, 59)
    fits = [np.mean([bearing_rule(t)(r["goal_bearing"]) == y for r, y in zip(ra, ya.tolist())]) for t in ts]
    t = float(ts[int(np.argmax(fits))])
    goal["true_goal_bearing_rule"] = {
        "threshold_rad": t,
        "val": float(np.mean([bearing_rule(t)(r["goal_bearing"]) == y for r, y in zip(rb, yb.tolist())])),
    }
    res["direction_of_the_named_goal"] = goal
    return write_result(res, out)


if __name__ == "__main__":
    if len(sys.argv) != 5:
        raise SystemExit(__doc__)
    main(*sys.argv[1:])
