"""Paired A/B of the U-Net's convolutions in the compiled study training step: torch's kernels vs
matrix multiplies (the path one robot's sampling takes), on synthetic study batches.

    python docs/results/speed-3k/diagnostics/mmtrain_ab.py   (from the repository root)
"""
import json
import time

import aqf.model.policy.denoiser as D
from aqf.train.bench import _batch
from study_step import study_step

orig = D._takes_matmul


def always(conv, x):
    return x.device.type == "cpu" and conv.groups == 1 and conv.dilation[0] == 1 and conv.padding_mode == "zeros"


cfg, model, builder, step = study_step(lr=1e-5)
bs = [_batch(builder, 16, cfg.sim.camera.height, cfg.sim.camera.width, i, cfg.policy.head.horizon) for i in range(4)]
for b in bs:
    step(b)
res = {"torch": [], "matmul": []}
for r in range(6):
    for name, f in (("torch", orig), ("matmul", always)) if r % 2 == 0 else (("matmul", always), ("torch", orig)):
        D._takes_matmul = f
        step(bs[0])
        t = time.perf_counter()
        for b in bs * 2:
            step(b)
        res[name].append((time.perf_counter() - t) / 8)
D._takes_matmul = orig
med = {k: sorted(v)[len(v) // 2] for k, v in res.items()}
print(json.dumps({"rounds": res, "median": med, "speedup_matmul": med["torch"] / med["matmul"]}, indent=1))
