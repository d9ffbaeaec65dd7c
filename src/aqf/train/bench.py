"""``aqf bench train``: policy-training speed and action-sampling latency at the configured preset.

* ``{df,aqf}_step_s`` / ``{df,aqf}_samples_per_s``: one optimizer step of the joint objective
  (r = 0.5, both branches) with each interface's ``train.policy.batch_setup`` (micro-batch x
  accumulation), forward + backward + gradient clipping + AdamW, median over ``steps`` timed steps
  after one warm-up (which compiles, where ``train.policy.compile`` is on: ``compiled``); batches
  are pre-encoded, so the image processor is not included (its cost is ``encode_ms_per_sample``);
* ``aqf_df_step_ratio``: AQF over DF step time with their preset batch setups (target <= 1.15),
  and ``aqf_df_step_ratio_same_micro_batch`` with both at the DF micro-batch;
* ``sample_{few,full}_ms``: sampling ``samples`` trajectories for one observation (interface +
  projector + denoising loop) with the configured few-step sampler and with the full DDPM chain;
* ``peak_rss_mb``: the process's peak resident memory;
* ``aqf_step_variants`` (``variants``: names of :data:`aqf.train.bench_variants.VARIANTS`): the
  Action QFormer's step with one change at a time (threads, micro-batch split, noise draws, frozen
  vision tower, reference routing, cached features, ``torch.compile``, row encoding, the system
  turn) as speedups
  over the configured step in the same round (:mod:`aqf.train.bench_variants`).
"""

from __future__ import annotations

import copy
import platform
import resource
import time

import numpy as np
import torch

from aqf.train.hf import adamw

TARGETS: dict = {"aqf_df_step_ratio": ("<=", 1.15)}
INSTRUCTIONS = ("move towards the chair on the left", "turn right", "go through the doorway", "follow the hallway")


def _batch(builder, n: int, H: int, W: int, seed: int, horizon: int) -> dict:
    rng = np.random.default_rng(seed)
    items = [
        builder.encode(
            rng.integers(0, 255, (H, W, 3), dtype=np.uint8), "find the fridge", INSTRUCTIONS[i % len(INSTRUCTIONS)]
        )
        for i in range(n)
    ]
    b = builder.collate(items)
    b["actions"] = torch.tensor(rng.normal(size=(n, horizon, 4)) * 0.3, dtype=torch.float32)
    b["action_mask"] = torch.ones(n, horizon, dtype=torch.bool)
    b["progress"] = torch.rand(n, horizon)
    b["sample_ids"] = torch.arange(n)
    return b


def run_bench(cfg, steps: int = 6, samples: int = 8, variants: tuple[str, ...] = (), repeats: int = 3) -> dict:
    from aqf.model.backbone import backbone_from_config
    from aqf.model.bench import median_time
    from aqf.model.modeling_vla import NavVLA
    from aqf.model.sequence import SequenceBuilder

    torch.manual_seed(cfg.seed)
    bb = backbone_from_config(cfg.backbone, seed=cfg.seed)
    builder = SequenceBuilder(bb.processor, cfg.backbone)
    H, W = cfg.sim.camera.height, cfg.sim.camera.width
    tp = cfg.train.policy
    res: dict = {
        "preset": cfg.preset,
        "torch_threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "routing": tp.routing,
        "compiled": bool(tp.compile),
        "compile_parts": list(tp.compile_parts) if tp.compile else [],
    }
    t = time.perf_counter()
    _batch(builder, 16, H, W, cfg.seed, cfg.policy.head.horizon)
    res["encode_ms_per_sample"] = (time.perf_counter() - t) / 16 * 1e3
    step_time: dict[tuple[str, int, int], float] = {}
    models = {}
    for name, short in (("direct_fusion", "df"), ("action_qformer", "aqf")):
        pc = copy.deepcopy(cfg.policy)
        pc.interface = name
        model = NavVLA(type(bb)(copy.deepcopy(bb.model), bb.processor, bb.path), pc, tp.routing, cfg.backbone, cfg.seed)
        model.train()
        model.r_loss_weight = 0.5
        if tp.compile:  # as training runs it (the warm-up step below compiles)
            from aqf.model.compiled import compile_for_training

            compile_for_training(model, tp.compile_parts)
        opt = adamw([p for p in model.parameters() if p.requires_grad], lr=tp.lr)
        models[name] = model
        micro, accum = tp.batch_for(name)
        df_micro = tp.batch_for("direct_fusion")[0]
        same_micro = (df_micro, max(1, micro * accum // df_micro))  # this interface at the DF micro-batch
        for micro, accum in {(micro, accum), same_micro}:
            batches = [_batch(builder, micro, H, W, cfg.seed + i, cfg.policy.head.horizon) for i in range(accum)]

            def step():
                opt.zero_grad(set_to_none=True)
                for b in batches:
                    (model(**b).loss / accum).backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), tp.max_grad_norm)
                opt.step()

            step()
            step_time[(name, micro, accum)] = median_time(step, steps)
        micro, accum = tp.batch_for(name)
        s = step_time[(name, micro, accum)]
        res[f"{short}_batch_setup"] = f"{micro}x{accum}"
        res[f"{short}_step_s"] = s
        res[f"{short}_samples_per_s"] = micro * accum / s
        res[f"{short}_action_side_parameters_m"] = (
            sum(p.numel() for p in list(model.interface.parameters()) + list(model.head.parameters())) / 1e6
        )
    res["aqf_df_step_ratio"] = res["aqf_step_s"] / res["df_step_s"]
    df_micro, df_accum = tp.batch_for("direct_fusion")
    aqf_same = [v for (n, m, a), v in step_time.items() if n == "action_qformer" and m == df_micro]
    if aqf_same:
        res["aqf_df_step_ratio_same_micro_batch"] = aqf_same[0] / step_time[("direct_fusion", df_micro, df_accum)]
    if variants:
        from aqf.train.bench_variants import step_variants

        micro, accum = tp.batch_for("action_qformer")
        horizon = cfg.policy.head.horizon

        builders = {cfg.backbone.system_prompt: builder}  # per system turn (the system_prompt variants)

        def make_batches(m: int, a: int, backbone_cfg=None) -> list[dict]:
            bc = backbone_cfg or cfg.backbone
            if bc.system_prompt not in builders:
                builders[bc.system_prompt] = SequenceBuilder(bb.processor, bc)
            return [_batch(builders[bc.system_prompt], m, H, W, cfg.seed + i, horizon) for i in range(a)]

        aqf = models["action_qformer"]
        res["aqf_step_variants"] = step_variants(aqf, make_batches, micro, accum, steps, repeats, tp, variants)
    model = models["action_qformer"].eval()
    b = _batch(builder, 1, H, W, cfg.seed, cfg.policy.head.horizon)
    pack = model.encode(b)
    gen = torch.Generator().manual_seed(cfg.seed)
    few = cfg.policy.head.inference_steps
    model.sample_actions(pack, samples, gen)
    res["sample_few_ms"] = median_time(lambda: model.sample_actions(pack, samples, gen), 10) * 1e3
    res["sample_few_steps"] = few
    res["sample_few_sampler"] = cfg.policy.head.sampler
    full = cfg.policy.head.train_timesteps
    sched = model.head.sample_scheduler
    from aqf.model.policy.modeling_policy import make_schedulers

    hc = copy.deepcopy(cfg.policy.head)
    hc.sampler = "ddpm"
    model.head.sample_scheduler = make_schedulers(hc)[1]
    res["sample_full_ms"] = median_time(lambda: model.sample_actions(pack, samples, gen, steps=full), 3) * 1e3
    res["sample_full_steps"] = full
    model.head.sample_scheduler = sched
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["targets_met"] = {k: (res[k] <= v if op == "<=" else res[k] >= v) for k, (op, v) in TARGETS.items()}
    return res
