"""metrics.json of docs/results/policy-study-2026-12-21 from a study folder's ``report/policies.json`` (written
by the study's report stage, :mod:`aqf.reproduce.report_policies`) and ``stages.json``, with issue
17's bars evaluated per policy:

    python3 docs/results/policy-study-2026-12-21/metrics_from_study.py runs/study docs/results/policy-study-2026-12-21/metrics.json \
        "WHAT RAN" ["COMMAND THAT MADE THE STUDY" ...]

The commands default to those of the 2026-12-20/21 study (object-only labels).
"""

import json
import platform
import sys
from pathlib import Path

BARS = (
    ("val.direction_agreement", ">=", 0.85),
    ("lr_cosine_action", "<=", 0.6),
    ("probes.directional_control", ">=", 0.80),
    ("probes.object_grounding", ">=", 0.50),
)
KEYS = ("reference", "df_reference", "df_full", "aqf_full")
OBJECT_ONLY_COMMANDS = (
    "aqf reproduce --preset study --seeds 1 --out runs/study  # at 51431ea: data, backbone, four 1000-step policies",
    "aqf reproduce --preset study --seeds 1 --out runs/study  # resumed at 8265579: every policy's open_loop "
    "stage (aqf eval open-loop on every val row) and the probes of all four; stopped before the closed loop",
    "python3 docs/results/policy-study-2026-12-21/metrics_from_study.py runs/study docs/results/policy-study-2026-12-21/metrics.json WHAT",
)


def value(entry: dict, dotted: str):
    for part in dotted.split("."):
        if not isinstance(entry, dict) or part not in entry:
            return None
        entry = entry[part]
    return entry


def bars(entry: dict) -> dict:
    out = {}
    for path, op, bar in BARS:
        v = value(entry, path)
        met = None if v is None else (v >= bar if op == ">=" else v <= bar)
        out[path] = {"bar": f"{op} {bar}", "value": v, "met": met}
    return out


def main(root: str, out: str, what: str, *commands: str) -> None:
    files = {name: Path(root) / name for name in ("report/policies.json", "stages.json")}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        sys.exit(f"error: not a finished study folder, missing {', '.join(missing)}")
    policies = json.loads(files["report/policies.json"].read_text())
    stages = json.loads(files["stages.json"].read_text())["stages"]
    res: dict = {"what": what, "study": Path(root).name}
    for key in KEYS:
        if key in policies:
            entry = {k: v for k, v in policies[key].items() if k != "probe_intervals"}
            res[key] = {**entry, "bars": bars(entry)}
    res["backbone"] = stages.get("backbone", {}).get("summary")
    res["stage_seconds"] = {k: v.get("seconds") for k, v in stages.items()}
    res["commands"] = [*(commands or OBJECT_ONLY_COMMANDS), "equivalent: " + policies["command"]]
    res["machine"] = {"cpu_cores": 2, "gpu": None, "platform": platform.platform()}
    Path(out).write_text(json.dumps(res, indent=1))
    print(json.dumps({k: {b: x["met"] for b, x in res[k]["bars"].items()} for k in KEYS if k in res}, indent=1))


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
