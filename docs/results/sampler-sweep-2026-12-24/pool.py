"""Pools the DF and AQF sampler sweeps (docs/results/sampler-sweep-2026-12-24) per point: success and
action direction with Wilson 95% intervals; prints a Markdown table."""
import json, math, sys
from pathlib import Path

def wilson(k, n, z=1.96):
    p = k / n; d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d; h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return 100 * p, 100 * (c - h), 100 * (c + h)

root = Path(sys.argv[1])
pts = {}
for m in ("direct_fusion", "action_qformer"):
    for p in json.loads((root / m / "sweep.json").read_text())["points"]:
        e = pts.setdefault((p["ddim_steps"], p["samples"]), {"s": [0, 0], "a": [0, 0], "ms": []})
        e["s"][0] += p["success"]["k"]; e["s"][1] += p["success"]["n"]
        e["a"][0] += p["action_direction"]["k"]; e["a"][1] += p["action_direction"]["n"]
        e["ms"].append(p.get("ms_diffusion_sampling_per_control_step"))
print("| DDIM steps | samples | success, DF + AQF (128 episodes) | action direction, DF + AQF | sampler ms / control step (DF, AQF; 8 envs) |")
print("|---|---|---|---|---|")
for (k, n), e in sorted(pts.items()):
    s, a = wilson(*e["s"]), wilson(*e["a"])
    ms = ", ".join(f"{x:.1f}" for x in e["ms"] if x is not None)
    print(f"| {k} | {n} | {s[0]:.1f}% [{s[1]:.1f}, {s[2]:.1f}] ({e['s'][0]}/{e['s'][1]}) | {a[0]:.1f}% [{a[1]:.1f}, {a[2]:.1f}] ({e['a'][0]}/{e['a'][1]}) | {ms} |")
