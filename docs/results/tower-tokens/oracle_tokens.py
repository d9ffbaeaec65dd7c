"""Is the tower's token content what limits reading the named goal's side? (issue 17)

The same three classifiers as ``../position/position_probe.py`` (attention from the goal category
to the tokens with / without the attended grid positions, an MLP on the tokens in grid order),
trained on the same ``move_towards`` rows, but fed *oracle tokens*: each merged token is the share
of its cell that each object category's bounding box covers (from the rows' ``visible_objects``),
on the 5 x 5 grid of 140-pixel frames and the 8 x 8 grid of 224-pixel frames. A perfect category
detector at that grid gives about these tokens (boxes, not masks), so their accuracy is what the
readers can get from these rows when the tokens are not the limit.

Usage: python oracle_tokens.py TRAIN_SPLIT VAL_SPLIT OUT.json
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "position"))
from position_probe import DIRECTIONS, goal_side_readers, grid_positions, is_goal_row, rows, write_result  # noqa: E402

FRAME_PX = 224  # the rows' boxes are in the rendered frame's pixels


def oracle_tokens(rs: list[dict], cats: list[str], grid: int) -> torch.Tensor:
    """(N, grid * grid, len(cats)) box coverage of each cell by each category."""
    out = np.zeros((len(rs), grid * grid, len(cats)), dtype=np.float32)
    edges = np.linspace(0, FRAME_PX, grid + 1)
    for n, r in enumerate(rs):
        for o in r["visible_objects"]:
            if o["category"] not in cats:
                continue
            x0, y0, x1, y1 = o["box"]
            ox = np.clip(np.minimum(edges[1:], x1) - np.maximum(edges[:-1], x0), 0, None)
            oy = np.clip(np.minimum(edges[1:], y1) - np.maximum(edges[:-1], y0), 0, None)
            cover = np.outer(oy, ox).reshape(-1) / (FRAME_PX / grid) ** 2
            c = cats.index(o["category"])
            out[n, :, c] = np.maximum(out[n, :, c], cover)
    return torch.from_numpy(out)


def goal_pixels(r: dict) -> int:
    """Pixels of the row's largest visible object of its goal category."""
    return max(o["pixels"] for o in r["visible_objects"] if o["category"] == r["object_category"])


def main(train_split: str, val_split: str, out: str, seed: int = 0) -> dict:
    rtr, rva = ([r for r in rows(split) if is_goal_row(r)] for split in (train_split, val_split))
    cats = sorted({o["category"] for r in rtr + rva for o in r["visible_objects"]})
    goal_cats = sorted({r["object_category"] for r in rtr})
    ca = torch.tensor([goal_cats.index(r["object_category"]) for r in rtr])
    cb = torch.tensor([goal_cats.index(r["object_category"]) for r in rva])
    ya = torch.tensor([DIRECTIONS.index(r["direction"]) for r in rtr])
    yb = torch.tensor([DIRECTIONS.index(r["direction"]) for r in rva])
    majority = collections.Counter(ya.tolist()).most_common(1)[0][0]
    res = {
        "train_rows": len(ya),
        "val_rows": len(yb),
        "categories": cats,
        "majority_baseline": float((yb == majority).float().mean()),
        "goal_pixels_val": {q: float(np.percentile([goal_pixels(r) for r in rva], q)) for q in (10, 25, 50, 75)},
    }
    for grid in (5, 8):
        a, b = oracle_tokens(rtr, cats, grid), oracle_tokens(rva, cats, grid)
        pos = grid_positions(grid, grid)
        res[f"grid_{grid}x{grid}"] = goal_side_readers(a, ca, ya, b, cb, yb, pos, len(goal_cats), seed)
    return write_result(res, out)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    main(*sys.argv[1:])
