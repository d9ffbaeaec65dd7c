"""Does training ask the policy to ground the object's name? On a split's ``move_towards`` rows,
how often the frame shows another object category besides the named goal (doors left out), and
how often one lies on the other side of the goal (bearings of opposite sign, more than 0.3 rad
apart), from the rows' ``visible_objects``:

    .venv/bin/python docs/results/policy-3k/visible_objects.py runs/study/data/train OUT.json [SHARDS]
"""

import ast
import json
import sys
from pathlib import Path

import numpy as np
from datasets import Dataset


def main(split: str, out: str, shards: str = "30") -> None:
    files = sorted(Path(split).glob("data-*.arrow"))[: int(shards)]
    if not files:
        sys.exit(f"error: no data-*.arrow shards in {split}")
    rows = other = other_side = 0
    categories = []
    for f in files:
        cols = ["template", "object_category", "visible_objects"]
        for r in Dataset.from_file(str(f)).select_columns(cols):
            if r["template"] != "move_towards":
                continue
            vis = r["visible_objects"]
            vis = ast.literal_eval(vis) if isinstance(vis, str) else vis
            goal = [v for v in vis if v["category"] == r["object_category"]]
            rest = [v for v in vis if v["category"] not in (r["object_category"], "door")]
            rows += 1
            categories.append(len({v["category"] for v in vis}))
            if goal and rest:
                other += 1
                gb = goal[0]["bearing"]
                other_side += any(np.sign(o["bearing"]) != np.sign(gb) and abs(o["bearing"] - gb) > 0.3 for o in rest)
    res = {
        "split": split,
        "shards": len(files),
        "move_towards_rows": rows,
        "another_category_visible": other / rows,
        "another_category_on_the_other_side": other_side / rows,
        "mean_categories_in_view": float(np.mean(categories)),
    }
    Path(out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(*sys.argv[1:])
