"""``aqf reproduce``: the whole study, staged and resumable, ending in report.md / report.html."""

from __future__ import annotations

from aqf.cli_args import add_config_args, positive_int


def cmd_reproduce(args) -> int:
    import time

    from aqf.reproduce.pipeline import Study, plan
    from aqf.reproduce.stages import open_study, run_stages

    overrides = list(args.overrides)
    if args.backbone:  # a given backbone is used as it is: no VL pretraining stage
        overrides += [f"backbone.source={args.backbone}", "reproduce.backbone_steps=0"]
    if args.full:
        overrides.append("reproduce.full=true")
    if args.seeds is not None:
        overrides.append(f"reproduce.seeds={args.seeds}")
    study = Study.create(args.preset, args.out, overrides)  # config errors before anything is written
    stages = plan(study)
    open_study(study.root, study.identity, force=args.force)
    t0 = time.time()
    run_stages(study.root, stages)
    print(f"report: {study.root / 'report.html'} and {study.root / 'report.md'} ({time.time() - t0:.0f} s in this run)")
    return 0


def register(sub) -> None:
    s = sub.add_parser(
        "reproduce",
        help="the paper's study end to end (data, backbone, policies, closed loop, probes, "
        "analysis) with report.md / report.html; resumable",
    )
    add_config_args(s)
    s.add_argument("--out", required=True, help="study folder (runs/NAME); rerunning resumes it")
    s.add_argument(
        "--full", action="store_true", help="also every routing setting and the four Action QFormer ablations"
    )
    s.add_argument(
        "--seeds",
        type=positive_int,
        default=None,
        help="repeat training and evaluation over this many seeds (default: reproduce.seeds of the preset)",
    )
    s.add_argument(
        "--force",
        action="store_true",
        help="the folder holds a study with another config: move it aside (NAME.replaced-TIME) and start anew",
    )
    s.set_defaults(func=cmd_reproduce)
