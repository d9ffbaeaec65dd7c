"""metrics.json of docs/results/policy-study from a study folder's report/policies.json (written by
the study's report stage) and stages.json, with issue 17's bars evaluated:

    python3 docs/results/policy-study/metrics_from_study.py runs/study docs/results/policy-study/metrics.json "WHAT RAN"
"""
import json, sys, platform, subprocess
root = sys.argv[1]; out = sys.argv[2]
pol = json.load(open(f"{root}/report/policies.json"))
stages = json.load(open(f"{root}/stages.json"))["stages"]
BARS = [("val.direction_agreement", ">=", 0.85), ("lr_cosine_action", "<=", 0.6),
        ("probes.directional_control", ">=", 0.80), ("probes.object_grounding", ">=", 0.50)]
def get(e, path):
    for p in path.split("."):
        if not isinstance(e, dict) or p not in e: return None
        e = e[p]
    return e
res = {"what": sys.argv[3] if len(sys.argv) > 3 else "", "study": root.split("/")[-1]}
for key in ("reference", "df_reference", "df_full", "aqf_full"):
    e = pol.get(key)
    if e is None: continue
    e = dict(e)
    e.pop("probe_intervals", None)
    e["bars"] = {p: {"bar": f"{op} {v}", "value": get(e, p),
                     "met": None if get(e, p) is None else (get(e, p) >= v if op == ">=" else get(e, p) <= v)}
                 for p, op, v in BARS}
    res[key] = e
res["backbone"] = stages.get("backbone", {}).get("summary")
res["stage_seconds"] = {k: v.get("seconds") for k, v in stages.items()}
res["commands"] = [
    "aqf reproduce --preset study --seeds 1 --out runs/study  # at 51431ea: data, backbone, the four 1000-step policies",
    "aqf reproduce --preset study --seeds 1 --out runs/study  # resumed at 8265579: every policy's open_loop stage (aqf eval open-loop on every val row) and the probes of all four; stopped before the closed loop",
    "python3 docs/results/policy-study/metrics_from_study.py runs/study docs/results/policy-study/metrics.json WHAT  # this file",
    "equivalent: " + pol["command"],
]
res["machine"] = {"cpu_cores": 2, "gpu": None, "platform": platform.platform()}
json.dump(res, open(out, "w"), indent=1)
print(json.dumps({k: {b: v["value"] for b, v in res[k]["bars"].items()} for k in res if isinstance(res.get(k), dict) and "bars" in res[k]}, indent=1))
