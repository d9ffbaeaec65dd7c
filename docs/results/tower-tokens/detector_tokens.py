"""The tower's own category detections as tokens (issue 17): does reading the goal's side fail on
the tower's token content or on learning a reader from its 256-dimensional tokens?

Phase 1 of the backbone (``aqf train vision``) trains the tower with a linear per-token category
head that is then discarded; its checkpoint keeps it. This applies that head to the cached tokens
(``aqf probe interface`` OUT/cache, the same tower) and feeds the per-token category probabilities
(sigmoid, 10 dimensions) to the classifiers of ``../position/position_probe.py`` and
``oracle_tokens.py``, on the same ``move_towards`` rows. Between the tower's raw tokens and the
oracle's box tokens, this says which of the two loses the points.

Usage: python detector_tokens.py PROBE_OUT PHASE1_CHECKPOINT TRAIN_SPLIT VAL_SPLIT OUT.json
(PHASE1_CHECKPOINT: ``OUT/checkpoints/checkpoint-N`` of the ``aqf train vision`` run whose tower
the cache was made with.)
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open

from aqf.sim.objects import CATEGORIES

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "position"))
from position_probe import (  # noqa: E402
    DIRECTIONS,
    goal_side_readers,
    grid_positions,
    is_goal_row,
    rows,
    tokens,
    write_result,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_tokens import goal_pixels, oracle_tokens  # noqa: E402


def detections(cache: str, checkpoint: str) -> torch.Tensor:
    """(N, T, C) sigmoid of phase 1's category head on the cached tokens."""
    with safe_open(f"{checkpoint}/model.safetensors", "pt") as f:
        w, b = f.get_tensor("head.weight"), f.get_tensor("head.bias")
    x, _ = tokens(cache)
    return torch.sigmoid(x @ w.t() + b)


def goal_probabilities(det: torch.Tensor, goal_categories: list[str]) -> torch.Tensor:
    """(N, T) each row's detection probability of its goal category per token (the head's outputs
    follow aqf.sim.objects.CATEGORIES)."""
    return torch.stack([det[i, :, CATEGORIES.index(c)] for i, c in enumerate(goal_categories)])


def goal_localisation(det: torch.Tensor, cat: torch.Tensor, rs: list[dict], cats: list[str], side: int) -> dict:
    """How often the token where the detector is surest of the goal category lies on the goal's
    box (oracle coverage > 0), overall and by the goal's size quartile; beside it the share of the
    frame's tokens the box touches (what a token picked at random would score)."""
    all_cats = sorted({o["category"] for r in rs for o in r["visible_objects"]} | set(cats))
    box = oracle_tokens(rs, all_cats, side)  # (N, T, C')
    goal_box = box[torch.arange(len(rs)), :, [all_cats.index(cats[int(c)]) for c in cat]] > 0  # (N, T)
    probs = goal_probabilities(det, [cats[int(c)] for c in cat])
    hit = goal_box[torch.arange(len(rs)), probs.argmax(-1)].float()
    size = np.array([goal_pixels(r) for r in rs])
    edges = np.percentile(size, [25, 50, 75])
    quart = np.digitize(size, edges)
    out = {"hit": float(hit.mean()), "random_token": float(goal_box.float().mean())}
    for q in range(4):
        m = torch.from_numpy(quart == q)
        out[f"hit_size_quartile_{q + 1}"] = float(hit[m].mean())
    out["size_quartile_edges_px"] = [float(e) for e in edges]
    return out


def argmax_column_rule(det_train, cat_train, y_train, det_val, cat_val, y_val, side: int) -> dict:
    """A reader without parameters to learn: the column of the token where the detector is surest of
    the goal category, mapped to the direction most common for that column on the training rows."""

    def column(det, cat):
        return (goal_probabilities(det, cat).argmax(-1) % side).numpy()

    ct, cv = column(det_train, cat_train), column(det_val, cat_val)
    yt, yv = y_train.numpy(), y_val.numpy()
    table = {int(c): int(collections.Counter(yt[ct == c]).most_common(1)[0][0]) for c in np.unique(ct)}
    pred = np.array([table.get(int(c), DIRECTIONS.index("straight")) for c in cv])
    return {
        "column_to_direction": {str(c): DIRECTIONS[d] for c, d in table.items()},
        "train": float(np.mean([table[int(c)] for c in ct] == yt)),
        "val": float(np.mean(pred == yv)),
    }


def main(probe_out: str, checkpoint: str, train_split: str, val_split: str, out: str, seed: int = 0) -> dict:
    xtr = detections(f"{probe_out}/cache/train.safetensors", checkpoint)
    xva = detections(f"{probe_out}/cache/val.safetensors", checkpoint)
    rtr, rva = rows(train_split), rows(val_split)
    if len(rtr) != len(xtr) or len(rva) != len(xva):
        raise SystemExit("the cache does not match the splits (row counts differ)")
    n = xtr.shape[1]
    side = int(round(n**0.5))
    cats = sorted({r["object_category"] for r in rtr if r["template"] == "move_towards"})

    def select(x, rs):
        idx = [i for i, r in enumerate(rs) if is_goal_row(r)]
        cat = torch.tensor([cats.index(rs[i]["object_category"]) for i in idx])
        return x[idx], cat, torch.tensor([DIRECTIONS.index(rs[i]["direction"]) for i in idx])

    a, ca, ya = select(xtr, rtr)
    b, cb, yb = select(xva, rva)
    majority = collections.Counter(ya.tolist()).most_common(1)[0][0]
    pos = grid_positions(side, side)
    res = {
        "train_rows": len(ya),
        "val_rows": len(yb),
        "majority_baseline": float((yb == majority).float().mean()),
        "goal_localisation_val": goal_localisation(b, cb, [r for r in rva if is_goal_row(r)], cats, side),
        "argmax_column_rule": argmax_column_rule(
            a, [cats[int(c)] for c in ca], ya, b, [cats[int(c)] for c in cb], yb, side
        ),
    }
    res.update(goal_side_readers(a, ca, ya, b, cb, yb, pos, len(cats), seed))
    return write_result(res, out)


if __name__ == "__main__":
    if len(sys.argv) != 6:
        raise SystemExit(__doc__)
    main(*sys.argv[1:])
