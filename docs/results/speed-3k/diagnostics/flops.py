"""FLOPs of one study policy step (forward + backward) and this CPU's sgemm throughput.

    python docs/results/speed-3k/diagnostics/flops.py > docs/results/speed-3k/diagnostics/flops.json
"""
import json, time, torch
from torch.utils.flop_counter import FlopCounterMode
from aqf.config import load_config
from aqf.model.modeling_vla import NavVLA
from aqf.model.sequence import SequenceBuilder
from aqf.train.bench import _batch
cfg = load_config("study")
torch.manual_seed(0)
res = {"torch_threads": torch.get_num_threads()}
for routing in ("action_update_blocked", "full_update"):
    model = NavVLA.from_config(cfg.policy, cfg.backbone, routing, 0, "cpu")
    builder = SequenceBuilder(model.processor, cfg.backbone)
    model.train(); model.r_loss_weight = 0.5
    b = _batch(builder, 16, cfg.sim.camera.height, cfg.sim.camera.width, 0, cfg.policy.head.horizon)
    fc = FlopCounterMode(display=False)
    with fc:
        model(**b).loss.backward()
    tot = fc.get_total_flops()
    by = {str(k): int(sum(v.values())) for k, v in fc.get_flop_counts().items() if "." not in str(k) or str(k).count(".") <= 2}
    res[routing] = {"total_gflop": tot / 1e9, "by_module_gflop": {k: v / 1e9 for k, v in sorted(by.items(), key=lambda kv: -kv[1])[:14]}}
for n in (256, 512, 1024, 2048):
    a, c = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3): a @ c
    reps = max(3, int(2e10 / (2 * n**3)))
    s = time.perf_counter()
    for _ in range(reps): a @ c
    dt = (time.perf_counter() - s) / reps
    res[f"sgemm_{n}_gflops"] = 2 * n**3 / dt / 1e9
print(json.dumps(res, indent=1))
