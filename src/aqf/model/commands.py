"""``aqf backbone`` (build-tiny, build-random, info), ``aqf train backbone`` and ``aqf bench backbone``."""

from __future__ import annotations

import json
from pathlib import Path

from aqf.cli_args import (
    add_command_group,
    add_config_args,
    add_json_arg,
    bench_command,
    config_from_args,
    positive_int,
    torch_device,
)


def _fresh_dir(path: str) -> Path:
    """``path`` checked to be absent or an empty folder, its parent writable (nothing is made yet)."""
    from aqf.errors import AQFError
    from aqf.io import ensure_writable_dir

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise AQFError(f"output '{p}' exists and is not a directory; choose a new one")
    if p.exists() and any(p.iterdir()):
        raise AQFError(f"output directory '{p}' is not empty; choose a new one")
    ensure_writable_dir(p.parent)
    return p


def cmd_build_tiny(args) -> int:
    from aqf.model.backbone import build_tiny, save_backbone

    cfg = config_from_args(args)
    from aqf.io import atomic_dir

    out = _fresh_dir(args.out)
    bb = build_tiny(cfg.backbone, seed=cfg.seed)
    with atomic_dir(out) as tmp:  # a full disk leaves no weightless folder behind
        save_backbone(bb, tmp)
    n = sum(p.numel() for p in bb.model.parameters())
    print(f"wrote a tiny Qwen2.5-VL ({n / 1e6:.2f} M parameters, vocabulary {len(bb.tokenizer)}) to {out}")
    return 0


def cmd_build_random(args) -> int:
    import torch

    from aqf.errors import AQFError
    from aqf.io import atomic_dir
    from aqf.model.backbone import SHAPES, Backbone, build_random, save_backbone
    from aqf.model.processor import build_processor
    from aqf.model.tokenizer import train_tokenizer

    cfg = config_from_args(args)
    if args.shape not in SHAPES:
        raise AQFError(f"unknown backbone shape '{args.shape}' (choose from {', '.join(SHAPES)})")
    out = _fresh_dir(args.out)
    tok = train_tokenizer(cfg.backbone.tiny.vocab_size, cfg.seed)
    proc = build_processor(tok, cfg.backbone.min_pixels, cfg.backbone.max_pixels)
    torch.manual_seed(cfg.seed)
    dtype = {"bfloat16": torch.bfloat16, "float32": torch.float32}[args.dtype]
    model = build_random(args.shape, tok, device=args.device, dtype=dtype)
    with atomic_dir(out) as tmp:
        save_backbone(Backbone(model, proc, "random"), tmp)
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote a randomly initialised {args.shape} ({n / 1e9:.3f} B parameters, {args.dtype}) to {out}")
    return 0


def cmd_info(args) -> int:
    from aqf.model.backbone import load_backbone

    cfg = config_from_args(args)
    bb = load_backbone(args.path, cfg.backbone)
    c = bb.model.config
    n = sum(p.numel() for p in bb.model.parameters())
    print(
        json.dumps(
            {
                "path": args.path,
                "parameters": n,
                "text_hidden_size": c.text_config.hidden_size,
                "text_layers": c.text_config.num_hidden_layers,
                "vision_depth": c.vision_config.depth,
                "vocabulary": len(bb.tokenizer),
                "ids": vars(bb.ids),
            },
            indent=2,
        )
    )
    return 0


def cmd_train_backbone(args) -> int:
    from aqf.train.pretrain_backbone import pretrain_backbone

    cfg = config_from_args(args)
    m = pretrain_backbone(
        args.data,
        args.out,
        cfg,
        val=args.val,
        shifted=args.shifted,
        steps=args.steps,
        command=getattr(args, "command_line", None),
    )
    print(
        f"trained {m['steps']} steps in {m['train_seconds']} s (final loss {m['train_loss']:.3f}); "
        f"backbone saved to {Path(args.out) / 'backbone'}"
    )
    for name, e in m["eval"].items():
        print(
            f"  {name:22s} grounding accuracy {100 * e['grounding_accuracy']:5.1f}% "
            f"(majority answer {100 * e['grounding_majority_baseline']:.1f}%), "
            f"instruction OOD {100 * e['instruction_ood_rate']:5.1f}%, exact {100 * e['instruction_exact_match']:.1f}% "
            f"({e['rows']} rows)"
        )
        forms = ", ".join(f"{k} {100 * v:.1f}%" for k, v in e.get("grounding_accuracy_by_question", {}).items())
        if forms:
            print(f"  {'':22s} grounding by question: {forms}")
    _print_competence(m)
    return 0


def cmd_train_vision(args) -> int:
    from aqf.train.pretrain_vision import pretrain_vision

    cfg = config_from_args(args)
    m = pretrain_vision(args.out, cfg, steps=args.steps)
    print(
        f"trained the vision tower {m['steps']} steps in {m['train_seconds']} s on {m['frames']['train']} frames "
        f"(rendered in {m['render_seconds']} s); backbone saved to {m['backbone']}"
    )
    _print_vision_scores(m)
    return 0


def _print_vision_scores(m: dict) -> None:
    for key in ("heldout", "shifted"):
        e, e0 = m[key], m["untrained_tower"][key]
        print(
            f"  {key:8s} object-token category accuracy {100 * e['object_token_accuracy']:.1f}% "
            f"(untrained tower {100 * e0['object_token_accuracy']:.1f}%, always '{m['majority_category']}' "
            f"{100 * e['majority_category_baseline']:.1f}%; {e['object_tokens']} tokens of {e['frames']} frames), "
            f"presence F1 {e['presence_f1']:.3f}"
            + (
                f", own column {100 * e['token_column_accuracy']:.1f}% "
                f"(untrained {100 * e0['token_column_accuracy']:.1f}%)"
                if "token_column_accuracy" in e
                else ""
            )
        )


def _print_competence(report: dict) -> None:
    for key, m in report.get("instruction", {}).items():
        print(
            f"{key}: direction accuracy {100 * m['direction_accuracy']:.1f}% on {m['rows']} rows "
            f"(majority direction '{m['majority_direction']}' {100 * m['majority_direction_baseline']:.1f}%, "
            f"name-the-goal {100 * m['name_the_goal_baseline']:.1f}%), OOD {100 * m['ood_rate']:.1f}%"
        )
        for group, g in m.get("by_goal_evidence", {}).items():
            print(
                f"  {group:16s} {g['rows']:5d} rows: {100 * g['direction_accuracy']:.1f}% "
                f"(perfect perceiver of the goal {100 * g['perception_rule_accuracy']:.1f}%, "
                f"majority '{g['majority_direction']}' {100 * g['majority_direction_baseline']:.1f}%)"
            )


def cmd_evaluate(args) -> int:
    from aqf.cli_args import config_from_args
    from aqf.train.pretrain_backbone import evaluate_saved_backbone

    cfg = config_from_args(args)
    r = evaluate_saved_backbone(args.path, cfg, args.val, args.shifted, args.out, getattr(args, "command_line", None))
    _print_competence(r)
    if args.out:
        print(f"report in {args.out}")
    return 0


def cmd_bench_backbone(args) -> int:
    from aqf.model.bench import TARGETS, run_bench

    cfg = config_from_args(args)
    return bench_command(
        args, TARGETS, lambda: run_bench(cfg, shape=args.shape, device=args.device, batch=args.batch, steps=args.steps)
    )


def register(sub) -> None:
    bsub = add_command_group(sub, "backbone", "the Qwen2.5-VL backbone: build-tiny, build-random, info, evaluate")
    s = bsub.add_parser("build-tiny", help="write a randomly initialised tiny Qwen2.5-VL as an HF checkpoint")
    add_config_args(s)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_build_tiny)
    s = bsub.add_parser("build-random", help="write a randomly initialised model of a given shape (e.g. the real 3B)")
    add_config_args(s)
    s.add_argument("--shape", default="qwen2.5-vl-3b", help="tiny or qwen2.5-vl-3b")
    s.add_argument("--device", type=torch_device, default="cpu")
    s.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_build_random)
    s = bsub.add_parser("info", help="load a local Qwen2.5-VL folder the way the project does and describe it")
    add_config_args(s)
    s.add_argument("path")
    s.set_defaults(func=cmd_info)
    s = bsub.add_parser(
        "evaluate",
        help="instruction competence (direction accuracy vs the majority direction, "
        "OOD, confusion) and grounding of a saved backbone on held-out splits",
    )
    add_config_args(s)
    s.add_argument("path", help="a backbone folder (RUN/backbone from `aqf train backbone`)")
    s.add_argument("--val", required=True, help="a held-out train-domain split made by `aqf data generate`")
    s.add_argument("--shifted", default=None, help="a shifted-domain split")
    s.add_argument("--out", default=None, help="write the report to this JSON file")
    s.set_defaults(func=cmd_evaluate)


def register_train(tsub) -> None:
    s = tsub.add_parser("backbone", help="vision-language pretraining of the backbone on simulator frames")
    add_config_args(s)
    s.add_argument("--data", required=True, help="a train split made by `aqf data generate`")
    s.add_argument("--val", default=None, help="held-out train-domain split (default: 10%% of --data episodes)")
    s.add_argument("--shifted", default=None, help="a shifted-domain split for the held-out report")
    s.add_argument("--steps", type=positive_int, default=None, help="optimizer steps (default train.backbone.steps)")
    s.add_argument("--out", required=True, help="run folder (re-running resumes from its last checkpoint)")
    s.set_defaults(func=cmd_train_backbone)


def register_train_vision(tsub) -> None:
    s = tsub.add_parser(
        "vision",
        help="pretrain the tiny backbone's vision tower on rendered frames (per-token object categories)",
    )
    add_config_args(s)
    s.add_argument("--steps", type=positive_int, default=None, help="optimizer steps (default train.vision.steps)")
    s.add_argument("--out", required=True, help="run folder (re-running resumes from its last checkpoint)")
    s.set_defaults(func=cmd_train_vision)


def register_bench(bsub) -> None:
    s = bsub.add_parser("backbone", help="forward+backward samples/s, visual tokens, generation latency, peak RSS")
    add_config_args(s)
    s.add_argument("--shape", default="tiny", help="tiny (default) or qwen2.5-vl-3b (random weights; GPU)")
    s.add_argument("--device", type=torch_device, default="cpu")
    s.add_argument("--batch", type=positive_int, default=8)
    s.add_argument("--steps", type=positive_int, default=10, help="timed training steps")
    add_json_arg(s, "runs/bench/backbone_bench.json")
    s.set_defaults(func=cmd_bench_backbone)
