"""Does a policy's heading follow the object its instruction names? On the object-grounding probe
(``aqf eval probes``' ``probes/items.json``), every view is asked "move towards the X" once per object
in the room; a policy that grounds X turns its chunk towards X, one that ignores X heads the same
way whatever is named. Per policy: the correlation between the named object's bearing and the mean
end bearing of the 8 sampled chunks, and the spread (standard deviation, degrees) of that end
bearing across the objects named in one view, beside the spread of the objects' own bearings:

    .venv/bin/python docs/results/policy-3k/object_heading.py OUT.json NAME=RUN/eval [NAME=RUN/eval ...]
"""

import json
import sys
from pathlib import Path

import numpy as np

from aqf.config import load_config
from aqf.eval.probe_baselines import region_bearing
from aqf.eval.probes import probe_items


def heading_stats(eval_dir: Path, preset: str = "study") -> dict:
    cfg = load_config(preset)
    items = {
        (it.scene.name, it.view, it.instruction): it
        for it in probe_items(cfg.eval.probes, cfg.sim.robot.radius)
        if it.family == "object_grounding"
    }
    path = eval_dir / "probes" / "items.json"
    if not path.is_file():
        sys.exit(f"error: {path} is missing (run aqf eval probes first)")
    target, policy, views = [], [], {}
    for rec in json.loads(path.read_text())["items"]:
        if rec["family"] != "object_grounding":
            continue
        it = items[(rec["scene"], rec["view"], rec["instruction"])]
        end = np.asarray(rec["samples"])[:, -1, :2]
        t, p = (
            float(np.degrees(region_bearing(it, it.scene.regions[it.target]))),
            float(np.degrees(np.arctan2(end[:, 1], end[:, 0])).mean()),
        )
        target.append(t)
        policy.append(p)
        views.setdefault((rec["scene"], rec["view"]), []).append((t, p))
    return {
        "pairs": len(target),
        "views": len(views),
        "correlation_target_vs_policy_bearing": float(np.corrcoef(target, policy)[0, 1]),
        "within_view_sd_deg_named_objects": float(np.mean([np.std([t for t, _ in v]) for v in views.values()])),
        "within_view_sd_deg_policy": float(np.mean([np.std([p for _, p in v]) for v in views.values()])),
    }


def measure_named(out: str, runs: tuple[str, ...], measure, what: str) -> dict:
    """``measure(PATH)`` for every ``NAME=PATH`` of ``runs``, written to ``out`` as ``{NAME: ...}``."""
    res = {}
    for arg in runs:
        name, sep, path = arg.partition("=")
        if not sep:
            sys.exit(f"error: expected NAME={what}, got {arg!r}")
        res[name] = measure(path)
    Path(out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return res


def main(out: str, *runs: str) -> None:
    measure_named(out, runs, lambda path: heading_stats(Path(path)), "RUN/eval")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(*sys.argv[1:])
