"""Paired A/B: torch.set_flush_denormal on vs off in the compiled study training step (real study data).

    python docs/results/speed-3k/diagnostics/ftz_ab.py   (from the repository root)
"""
import json
import time

import torch
from study_step import real_batches, study_step

cfg, model, builder, step = study_step()
bs = real_batches(cfg, builder, 24)
for b in bs[:4]:
    step(b)
res = {"ftz": [], "plain": []}
k = 0
for r in range(10):
    for name in ("ftz", "plain") if r % 2 == 0 else ("plain", "ftz"):
        torch.set_flush_denormal(name == "ftz")
        ts = []
        for _ in range(6):
            b = bs[k % len(bs)]
            k += 1
            s = time.perf_counter()
            step(b)
            ts.append(time.perf_counter() - s)
        res[name].append(sorted(ts)[3])
    print(r, {n: round(v[-1], 3) for n, v in res.items()}, flush=True)
med = {n: sorted(v)[len(v) // 2] for n, v in res.items()}
print(json.dumps({"median": med, "speedup_ftz": med["plain"] / med["ftz"]}))
