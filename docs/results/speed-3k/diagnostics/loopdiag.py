"""Per-step time of the compiled study step on synthetic vs real batches (diagnostic, issue 17).

    python docs/results/speed-3k/diagnostics/loopdiag.py synth|real|realpad T [prof]   (from the repository root)

"""
import json
import sys
import time

import torch
from aqf.train.bench import _batch
from study_step import real_batches, study_step

mode = sys.argv[1]
cfg, model, builder, step = study_step(lr=1e-4)
H, W = cfg.sim.camera.height, cfg.sim.camera.width
N = 40
if mode == "synth":
    batches = [_batch(builder, 16, H, W, i, cfg.policy.head.horizon) for i in range(4)] * (N // 4)
else:
    s = time.perf_counter()
    batches = real_batches(cfg, builder, N)  # the split loaded, rows read, encoded and collated
    print("load + encode + collate per step", (time.perf_counter() - s) / N, flush=True)
    lens = [b["input_ids"].shape[1] for b in batches]
    print("T range", min(lens), max(lens), flush=True)
    if mode == "realpad":  # every batch padded to one length T
        T = int(sys.argv[2])
        for b in batches:
            n = b["input_ids"].shape[1]
            for k, fill in (("input_ids", builder.ids.pad), ("labels", -100), ("attention_mask", 0), ("mm_token_type_ids", 0)):
                b[k] = torch.cat([b[k], torch.full((16, T - n), fill, dtype=b[k].dtype)], 1)
times = []
for b in batches:
    t0 = time.perf_counter()
    step(b)
    times.append(time.perf_counter() - t0)
later = sorted(times[5:])
print(json.dumps({"mode": mode, "first_s": times[0], "median_s": later[len(later) // 2]}), flush=True)
if "prof" in sys.argv[2:]:
    from torch.profiler import profile

    with profile() as prof:
        for b in batches[:10]:
            step(b)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30))
