"""``aqf train policy``, ``aqf probe interface`` and ``aqf bench train``."""

from __future__ import annotations

from pathlib import Path

from aqf.cli_args import add_config_args, add_json_arg, bench_command, config_from_args, positive_int


def _policy_overrides(args) -> list[str]:
    extra = []
    if getattr(args, "interface", None):
        from aqf.errors import check_choice
        from aqf.model.interfaces import all_ablations, interface_names

        ablations = all_ablations()
        check_choice("interface", args.interface, interface_names() + tuple(ablations))
        extra += (
            list(ablations[args.interface]) if args.interface in ablations else [f"policy.interface={args.interface}"]
        )
    if getattr(args, "routing", None):
        from aqf.errors import check_choice
        from aqf.model.routing import ROUTINGS

        check_choice("gradient routing", args.routing, ROUTINGS)
        extra.append(f"train.policy.routing={args.routing}")
    return extra


def resolve_deepspeed(name_or_path: str) -> str:
    """A DeepSpeed config: an existing JSON path, or the name of one shipped with the package
    (``zero2`` -> ``aqf/configs/deepspeed/zero2.json``)."""
    from aqf.config import packaged_path
    from aqf.errors import AQFError

    if Path(name_or_path).is_file():
        return name_or_path
    shipped = packaged_path("configs") / "deepspeed"
    candidate = shipped / f"{name_or_path}.json"
    if candidate.is_file():
        return str(candidate)
    names = sorted(p.stem for p in shipped.glob("*.json"))
    raise AQFError(
        f"DeepSpeed config '{name_or_path}' is neither a file nor a shipped config "
        f"(shipped: {', '.join(names) or 'none'})"
    )


def cmd_train_policy(args) -> int:
    from aqf.train.train_policy import train_policy

    args.overrides = list(args.overrides) + _policy_overrides(args)
    cfg = config_from_args(args)
    deepspeed = resolve_deepspeed(args.deepspeed) if args.deepspeed else None
    m = train_policy(args.data, args.out, cfg, val=args.val, steps=args.steps, deepspeed=deepspeed)
    if not m["main_process"]:
        return 0  # the other ranks of a data-parallel run stay quiet
    print(
        f"trained {m['interface']} ({m['routing']}) for {m['steps']} steps in {m['train_seconds']} s, "
        f"effective batch {m['effective_batch']} ({m['batch_setup'][0]} x {m['batch_setup'][1]} x {m['world_size']} "
        f"process(es)); final loss {m['train_loss']:.4f}; policy saved to {Path(args.out) / 'policy'}"
    )
    ol = m.get("open_loop")
    if ol and "ade_m" in ol:
        print(
            f"  open loop on {ol['rows_with_motion']} held-out rows (oracle instruction, medoid of {ol['num_samples']} "
            f"samples): ADE {ol['ade_m']:.3f} m, FDE {ol['fde_m']:.3f} m, best-of-N ADE {ol['min_ade_m']:.3f} m, "
            f"direction agreement {100 * ol['direction_agreement']:.1f}% "
            f"(mean-chunk baseline ADE {ol.get('mean_chunk_baseline_ade_m', float('nan')):.3f} m)"
        )
    lr = (ol or {}).get("left_right")
    if lr:
        n = lr["rows"]
        print(
            f"  left vs right ({n['left']} / {n['right']} rows, centred on {n['neutral']} move-forward rows) at "
            f"Action / Action Repr.: cosine {lr['action']['cosine']:.3f} / {lr['action_repr']['cosine']:.3f}, centred "
            f"{lr['action']['centred_cosine']:.3f} / {lr['action_repr']['centred_cosine']:.3f}, probe "
            f"{100 * lr['action']['probe_accuracy']:.1f}% / {100 * lr['action_repr']['probe_accuracy']:.1f}%"
        )
    return 0


def _variant_names(text: str | None) -> tuple[str, ...]:
    """``--variants`` as variant names (empty: none); an unknown name is an error naming the known ones."""
    from aqf.errors import AQFError
    from aqf.train.bench_variants import VARIANTS, is_variant

    if text is None:
        return ()
    if text == "all":
        return VARIANTS
    names = tuple(v.strip() for v in text.split(",") if v.strip())
    unknown = [v for v in names if not is_variant(v)]
    if unknown or not names:
        what = ", ".join(unknown) or repr(text)
        raise AQFError(
            f"unknown training-step variant(s) {what}; choose from {', '.join(VARIANTS)} "
            "(or compile=PART+PART with parts language_model, interface, denoiser, vision_tower)"
        )
    return names


def cmd_bench_train(args) -> int:
    from aqf.train.bench import TARGETS, run_bench

    cfg = config_from_args(args)
    res: dict = {}

    def run() -> dict:
        res.update(run_bench(cfg, steps=args.steps, samples=args.samples, variants=_variant_names(args.variants)))
        return res

    rc = bench_command(args, TARGETS, run)
    if "aqf_step_variants" in res:
        from aqf.train.bench_variants import variant_lines

        print("\n".join(variant_lines(res["aqf_step_variants"])))
    return rc


def _add_split_args(s, val_help: str, val_required: bool = False) -> None:
    """The config options, ``--data`` (a train split) and ``--val`` of a training-like command."""
    add_config_args(s)
    s.add_argument("--data", required=True, help="a train split made by `aqf data generate`")
    s.add_argument("--val", required=val_required, default=None, help=val_help)


def register_train(tsub) -> None:
    s = tsub.add_parser("policy", help="joint language-action training of an interface + diffusion policy head")
    _add_split_args(
        s, "held-out split for the open-loop report (default: train.policy.val_fraction of --data episodes)"
    )
    s.add_argument(
        "--interface",
        default=None,
        help="direct_fusion, action_qformer, or an Action QFormer ablation: "
        "image_latent, query_only, reduced_depth, reduced_queries",
    )
    s.add_argument(
        "--routing",
        default=None,
        help="gradient routing: action_update_blocked, lang_backbone_blocked, "
        "vision_encoder_frozen, full_update, block_image_route, "
        "block_instruction_route",
    )
    s.add_argument("--steps", type=positive_int, default=None, help="optimizer steps (default train.policy.steps)")
    s.add_argument(
        "--deepspeed",
        default=None,
        metavar="JSON",
        help="a DeepSpeed config: a JSON path or a shipped name (zero2; GPU)",
    )
    s.add_argument("--out", required=True, help="run folder (re-running resumes from its last checkpoint)")
    s.set_defaults(func=cmd_train_policy)


def register_bench(bsub) -> None:
    s = bsub.add_parser(
        "train",
        help="policy training step time and samples/s for DF and AQF, AQF/DF ratio, peak RSS, "
        "action sampling latency (few-step vs full chain)",
    )
    add_config_args(s)
    s.add_argument("--steps", type=positive_int, default=6, help="timed optimizer steps per interface")
    s.add_argument("--samples", type=positive_int, default=8, help="trajectories per sampling call")
    s.add_argument(
        "--variants",
        nargs="?",
        const="all",
        default=None,
        help="also time the Action QFormer's step with one change at a time (threads, micro-batch, noise "
        "draws, frozen vision tower, reference routing, cached features, torch.compile, row encoding, the "
        "system turn), as speedups; optionally a comma-separated subset, e.g. --variants "
        "micro_batch=8,system_prompt=on",
    )
    add_json_arg(s, "runs/bench/train_bench.json")
    s.set_defaults(func=cmd_bench_train)


def cmd_probe_interface(args) -> int:
    from aqf.train.feature_probe import run_probe

    cfg = config_from_args(args)
    layers = [int(x) for x in args.layers.split(",")] if args.layers else None
    interfaces = args.interfaces.split(",") if args.interfaces else None
    res = run_probe(
        cfg,
        args.data,
        args.val,
        args.out,
        layers,
        interfaces,
        args.steps,
        show_progress=not args.quiet,
        command=args.command_line,
    )
    print((Path(args.out) / "probe.md").read_text(), end="")
    print(f"wrote {Path(args.out) / 'probe.json'} ({len(res['runs'])} probe runs)")
    return 0


def register_probe(sub) -> None:
    from aqf.cli_args import add_command_group

    psub = add_command_group(
        sub, "probe", "fast diagnostics on cached features of a frozen backbone (interface: interface + head)"
    )
    s = psub.add_parser(
        "interface",
        help="train interface + diffusion head on a frozen backbone's cached parse_pack features, per hidden "
        "layer and interface, and score them open loop",
    )
    _add_split_args(s, "a held-out split for the open-loop scores", val_required=True)
    s.add_argument("--layers", help="comma-separated backbone.hidden_layer values (0 = embeddings, -1 = last)")
    s.add_argument("--interfaces", help="comma-separated interface names (default direct_fusion,action_qformer)")
    s.add_argument(
        "--steps", type=positive_int, default=None, help="optimizer steps per probe (default train.policy.steps)"
    )
    s.add_argument("--out", required=True, help="output folder (its cache/ is reused while backbone and data match)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=cmd_probe_interface)
