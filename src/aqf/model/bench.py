"""``aqf bench backbone``: training throughput, visual tokens, instruction latency and memory.

* ``train_samples_per_s``: forward + backward + AdamW step on batches of ``batch`` samples (one
  224x224 frame, a task text and an instruction each), after two warm-up steps;
* ``visual_tokens_per_image`` at the configured pixel budget;
* ``generate_12_tokens_ms`` (batch 1): prefill + 12 decode steps collecting hidden states, with
  parse_pack built from them (KV-cache reuse), and ``generate_12_tokens_second_pass_ms``: the same
  generation followed by the full teacher-forced forward a pack would need without that reuse;
* ``peak_rss_mb`` of the process (and ``cuda_peak_mb`` on a GPU).
"""

from __future__ import annotations

import platform
import resource
import statistics
import time

import numpy as np
import torch

TARGETS: dict = {}
INSTRUCTION = "move towards the chair on the left"


def median_time(fn, repeats: int) -> float:
    """Median wall time of ``repeats`` calls of ``fn`` (seconds; waits for the GPU when there is one)."""
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def run_bench(cfg, shape: str = "tiny", device: str = "cpu", batch: int = 8, steps: int = 10) -> dict:
    from aqf.model.backbone import Backbone, build_random, build_tiny
    from aqf.model.decoding import generate_instructions
    from aqf.model.losses import language_loss
    from aqf.model.parse_pack import build_parse_pack
    from aqf.model.processor import build_processor, visual_tokens
    from aqf.model.sequence import SequenceBuilder

    torch.manual_seed(cfg.seed)
    bc = cfg.backbone
    if shape == "tiny":
        bb = build_tiny(bc, cfg.seed)
        bb.model.to(device)
    else:
        tiny = build_tiny(bc, cfg.seed)
        proc = build_processor(tiny.tokenizer, bc.min_pixels, bc.max_pixels)
        dtype = torch.bfloat16 if str(device).startswith("cuda") else torch.float32
        bb = Backbone(build_random(shape, tiny.tokenizer, device=device, dtype=dtype), proc, shape)
    model, ids = bb.model, bb.ids
    builder = SequenceBuilder(bb.processor, bc)
    H, W = cfg.sim.camera.height, cfg.sim.camera.width
    rng = np.random.default_rng(cfg.seed)
    frames = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(batch)]
    enc = builder.collate([builder.encode(f, "find the fridge", INSTRUCTION) for f in frames])
    enc = {k: v.to(device) for k, v in enc.items()}
    labels = enc.pop("labels")
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    model.train()

    def step():
        out = model(**enc)
        language_loss(out.logits, labels, ids.instr_start, ids.instr_end).total.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    for _ in range(2):
        step()
    t_step = median_time(step, steps)
    model.eval()
    prompt = builder.collate([builder.encode_prompt(frames[0], "find the fridge")], "left")
    prompt = {k: v.to(device) for k, v in prompt.items()}

    def with_reuse():
        generate_instructions(model, bb.tokenizer, prompt, max_new_tokens=12, stop_at_end=False)

    def second_pass():
        g = generate_instructions(model, bb.tokenizer, prompt, max_new_tokens=12, stop_at_end=False, build_pack=False)
        with torch.no_grad():
            out = model(
                input_ids=g.sequences,
                attention_mask=g.attention_mask,
                pixel_values=prompt["pixel_values"],
                image_grid_thw=prompt["image_grid_thw"],
                mm_token_type_ids=(g.sequences == ids.image).long(),
                output_hidden_states=True,
            )
        build_parse_pack(
            g.sequences,
            out.hidden_states[-1],
            list(out.image_outputs.pooler_output),
            ids,
            attention_mask=g.attention_mask,
            generated_from=g.prompt_length,
        )

    with_reuse()
    res = {
        "shape": shape,
        "device": str(device),
        "batch": batch,
        "image": f"{W}x{H}",
        "parameters_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "visual_tokens_per_image": int(visual_tokens(bb.processor, H, W)),
        "sequence_length": int(enc["input_ids"].shape[1]),
        "train_step_s": t_step,
        "train_samples_per_s": batch / t_step,
        "generate_12_tokens_ms": 1e3 * median_time(with_reuse, 5),
        "generate_12_tokens_second_pass_ms": 1e3 * median_time(second_pass, 5),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
    if torch.cuda.is_available() and str(device).startswith("cuda"):
        res["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    res["targets_met"] = {}
    return res
