"""What each compiled part of policy training costs at a cold start and buys per step (issue 17).

For each set of ``train.policy.compile_parts`` (and eager), a fresh process with an empty Inductor
cache (``TORCHINDUCTOR_CACHE_DIR`` in a new temporary folder) builds the study preset's Action
QFormer on the tiny backbone (random weights: the cost does not depend on them), routing
``action_update_blocked``, compiles the parts as ``aqf train policy`` does
(:func:`aqf.model.compiled.compile_for_training`) and times 12 optimizer steps on 4 synthetic
16-row batches (``aqf bench train``'s): the first step (compiling included) and the median of the
last 10. Run alone: the parts' processes run one after another.

    python docs/results/speed-3k/compile_cost.py OUT.json
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

SETS = (
    "eager",
    "language_model",
    "vision_tower",
    "language_model+vision_tower",
    "interface",
    "denoiser",
    "language_model+interface+denoiser+vision_tower",
)


def one(parts: str) -> dict:
    import copy

    import torch

    from aqf.config import load_config
    from aqf.model.backbone import backbone_from_config
    from aqf.model.compiled import compile_for_training
    from aqf.model.modeling_vla import NavVLA
    from aqf.model.sequence import SequenceBuilder
    from aqf.train.bench import _batch
    from aqf.train.hf import adamw

    cfg = load_config("study")
    torch.manual_seed(0)
    bb = backbone_from_config(cfg.backbone, seed=0)
    builder = SequenceBuilder(bb.processor, cfg.backbone)
    pc = copy.deepcopy(cfg.policy)
    pc.interface = "action_qformer"
    model = NavVLA(bb, pc, "action_update_blocked", cfg.backbone, 0)
    model.train()
    model.r_loss_weight = 0.5
    if parts != "eager":
        compile_for_training(model, parts.split("+"))
    opt = adamw([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    H, W = cfg.sim.camera.height, cfg.sim.camera.width
    batches = [_batch(builder, 16, H, W, i, cfg.policy.head.horizon) for i in range(4)] * 3
    times = []
    for b in batches:
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        model(**b).loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    later = sorted(times[2:])
    return {
        "parts": parts,
        "first_step_s": times[0],
        "step_s": later[len(later) // 2],
        "threads": torch.get_num_threads(),
    }


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--one":
        print(json.dumps(one(sys.argv[2])))
        return
    out = sys.argv[1]
    rows = []
    for parts in SETS:
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
            res = subprocess.run(
                [sys.executable, __file__, "--one", parts], env=env, capture_output=True, text=True, check=True
            )
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
        print(f"{parts:48s} first step {rows[-1]['first_step_s']:7.1f} s   later {rows[-1]['step_s']:.3f} s", flush=True)
    with open(out, "w") as f:
        json.dump({"what": __doc__.split("\n\n")[0], "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
