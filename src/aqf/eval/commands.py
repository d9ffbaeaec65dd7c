"""``aqf eval closed-loop | probes | compare`` and ``aqf bench inference``."""

from __future__ import annotations

from pathlib import Path

from aqf.cli_args import add_command_group, add_json_arg, bench_command, positive_int


def _default_out(checkpoint: str) -> str:
    """runs/X/policy -> runs/X/eval (next to the training run); else CKPT/../eval-NAME."""
    p = Path(checkpoint).resolve()
    return str(p.parent / "eval") if p.name == "policy" else str(p.parent / f"eval-{p.name}")


def _eval_args(s) -> None:
    s.add_argument("--checkpoint", required=True, help="a policy folder (runs/NAME/policy from `aqf train policy`)")
    s.add_argument("--out", default=None, help="evaluation folder (default: eval/ next to the checkpoint); "
                                               "re-running resumes it")
    s.add_argument("--name", default=None, help="model name in the tables (default: from the checkpoint)")
    s.add_argument("--preset", default=None, help="take the eval settings from this preset (checked against the "
                                                  "checkpoint; default: the checkpoint's own config)")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting, e.g. --set eval.closed_loop.envs=4 (repeatable)")
    s.add_argument("--device", default="cpu")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")


def _print_closed_loop(res: dict) -> None:
    from aqf.eval.tables import closed_loop_tables
    t = closed_loop_tables([res])
    if t:
        print(t["percent"])


def cmd_closed_loop(args) -> int:
    from aqf.eval.evaluate import evaluate_closed_loop
    from aqf.sim.scenarios import CLOSED_LOOP_SCENARIOS
    over = list(args.overrides)
    if args.scenarios:
        names = list(CLOSED_LOOP_SCENARIOS) if args.scenarios == "all" else [x.strip() for x in args.scenarios.split(",")
                                                                            if x.strip()]
        over.append(f"eval.closed_loop.scenarios=[{','.join(names)}]")
    if args.episodes:
        over.append(f"eval.closed_loop.episodes={args.episodes}")
    if args.domain:
        over.append(f"eval.closed_loop.domain={args.domain}")
    if args.envs:
        over.append(f"eval.closed_loop.envs={args.envs}")
    modes = ["generated", "given"] if args.instructions == "both" else [args.instructions]
    out = args.out or _default_out(args.checkpoint)
    res = evaluate_closed_loop(args.checkpoint, out, args.preset, over, modes, args.name, args.device,
                               not args.no_progress)
    _print_closed_loop(res)
    print(f"results in {out}/results.md (json, csv, figures/)")
    return 0


def cmd_probes(args) -> int:
    from aqf.eval.evaluate import evaluate_probes
    from aqf.eval.tables import probe_table
    over = list(args.overrides)
    if args.families:
        over.append(f"eval.probes.families=[{args.families}]")
    out = args.out or _default_out(args.checkpoint)
    res = evaluate_probes(args.checkpoint, out, args.preset, over, args.name, args.device, not args.no_progress)
    print(probe_table([res]))
    print(f"results in {out}/results.md")
    return 0


def cmd_compare(args) -> int:
    from aqf.eval.results import compare_runs
    from aqf.eval.tables import closed_loop_tables, probe_table
    res = compare_runs(args.runs, args.out)
    t = closed_loop_tables(res["results"])
    if t:
        print(t["percent"])
    pt = probe_table(res["results"])
    if pt:
        print(pt)
    print(f"comparison in {args.out}/compare.md")
    return 0


def cmd_bench_inference(args) -> int:
    from aqf.cli_args import config_from_args
    from aqf.eval.bench import TARGETS, run_bench
    cfg = config_from_args(args)
    steps = [int(x) for x in args.sampling_steps.split(",")] if args.sampling_steps else []
    return bench_command(args, TARGETS, lambda: run_bench(cfg, args.checkpoint, episodes=args.episodes,
                                                          envs=args.envs, sweep_steps=steps,
                                                          sweep_episodes=args.sweep_episodes))


def register(sub) -> None:
    esub = add_command_group(sub, "eval", "evaluation: closed-loop ObjectNav, fixed-instruction probes, comparisons")
    s = esub.add_parser("closed-loop", help="closed-loop runs of a policy on the test scenarios (both instruction modes)")
    _eval_args(s)
    s.add_argument("--scenarios", default=None, help="'all' or a comma list of fridge_far_target, door_obstacle, "
                                                     "chair_turn_around, table_sharp_turn")
    s.add_argument("--episodes", type=positive_int, default=None, help="episodes per scenario")
    s.add_argument("--domain", default=None, help="visual domain of the scenes: shifted (default) or train")
    s.add_argument("--instructions", choices=["generated", "given", "both"], default="both",
                   help="generated by the policy, given by the oracle labeler, or both (default)")
    s.add_argument("--envs", type=positive_int, default=None, help="environments stepped together")
    s.set_defaults(func=cmd_closed_loop)
    s = esub.add_parser("probes", help="fixed-instruction action-generation probes (three families, both domains)")
    _eval_args(s)
    s.add_argument("--families", default=None, help="comma list of directional_control, object_grounding, "
                                                    "motion_templates (default all)")
    s.set_defaults(func=cmd_probes)
    s = esub.add_parser("compare", help="side-by-side tables and bar charts of several evaluation folders")
    s.add_argument("runs", nargs="+", help="evaluation folders")
    s.add_argument("--out", required=True, help="output folder")
    s.set_defaults(func=cmd_compare)


def register_bench(bsub) -> None:
    from aqf.cli_args import add_config_args
    s = bsub.add_parser("inference", help="closed-loop control steps/s and the per-step latency breakdown for DF and "
                                          "AQF; success vs diffusion sampling steps")
    add_config_args(s)
    s.add_argument("--checkpoint", action="append", default=[], metavar="CKPT",
                   help="a trained policy to time (repeatable; default: untrained tiny DF and AQF built here)")
    s.add_argument("--episodes", type=positive_int, default=8, help="episodes per model (door_obstacle, shifted)")
    s.add_argument("--envs", type=positive_int, default=8, help="environments stepped together")
    s.add_argument("--sampling-steps", default=None, metavar="LIST",
                   help="comma list of DDIM step counts for the success sweep (needs --checkpoint), e.g. 2,5,10")
    s.add_argument("--sweep-episodes", type=positive_int, default=8, help="given-instruction episodes per sweep point")
    add_json_arg(s, "runs/bench/inference_bench.json")
    s.set_defaults(func=cmd_bench_inference)
