"""``aqf analyze``."""

from __future__ import annotations

from aqf.cli_args import add_config_args, config_from_args


def cmd_analyze(args) -> int:
    from aqf.analysis.analyze import analyze
    from aqf.analysis.report import tables

    cfg = config_from_args(args)
    res = analyze(
        args.run,
        args.data,
        args.out,
        cfg.analysis,
        cfg.seed,
        over_training=not args.no_over_training,
        show_progress=not args.no_progress,
    )
    t = tables(res)
    print(t["distinction"])
    if res["rewriting"]:
        print(t["tokenwise"])
    print(f"tables and figures in {args.out}/analysis.md (json, csv, figures/)")
    return 0


def register(sub) -> None:
    s = sub.add_parser(
        "analyze",
        help="mechanistic analysis of training runs: left-right distinction, gradient norms, "
        "token rewriting, attention stability against the action_update_blocked reference",
    )
    add_config_args(s)
    s.add_argument(
        "--run",
        action="append",
        required=True,
        metavar="DIR",
        help="a training run folder (or policy folder); repeat for every routing setting and interface, "
        "including each interface's action_update_blocked reference",
    )
    s.add_argument("--data", required=True, help="a data split (e.g. the shifted or held-out split) to analyse on")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--no-over-training", action="store_true", help="skip the saved intermediate checkpoints")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=cmd_analyze)
