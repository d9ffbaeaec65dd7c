"""``aqf reproduce``: the whole study, staged and resumable, ending in report.md / report.html."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aqf.cli_args import add_config_args, positive_int


def _worker(preset: str, out: str, overrides: list[str]):
    """The command line that runs one stage of this study in its own process (``--jobs``)."""

    def argv(key: str, summary: Path) -> list[str]:
        sets = [a for o in overrides for a in ("--set", o)]
        return [sys.executable, "-m", "aqf", "reproduce", "--preset", preset, "--out", out, *sets] + [
            "--run-stage",
            key,
            "--stage-summary",
            str(summary),
        ]

    return argv


def _run_one_stage(stages, key: str, summary: str) -> int:
    from aqf.errors import AQFError
    from aqf.io import atomic_write_json

    if not summary:
        raise AQFError("--run-stage needs --stage-summary (the file the stage's summary is written to)")
    stage = next((s for s in stages if s.key == key), None)
    if stage is None:
        raise AQFError(f"this study's plan has no stage '{key}' (its stages: {', '.join(s.key for s in stages)})")
    atomic_write_json(Path(summary), stage.run() or {})
    return 0


def cmd_reproduce(args) -> int:
    import time

    from aqf.reproduce.pipeline import Study, plan
    from aqf.reproduce.stage_state import stages_until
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
    if args.run_stage:  # a worker of a --jobs run: its parent opened the study and records the stage
        return _run_one_stage(stages, args.run_stage, args.stage_summary)
    if args.until:  # checked before the folder is opened
        stages = stages_until(stages, args.until)
    if args.list_stages:
        for s in stages:
            print(f"{s.key:<58} {s.title}")
        return 0
    open_study(study.root, study.identity, force=args.force)
    t0 = time.time()
    worker = _worker(args.preset, str(study.root), overrides) if args.jobs > 1 else None
    run_stages(study.root, stages, jobs=args.jobs, worker=worker)
    if args.until:
        print(
            f"stopped after '{args.until}' as asked ({time.time() - t0:.0f} s in this run); "
            "rerun without --until to go on"
        )
        return 0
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
    s.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="run up to N independent stages at once (data splits beside the vision tower's "
        "pretraining, the policies' trainings and evaluations), each in its own process with "
        "cores/N torch threads; 2 on a 2-core CPU is what make demo runs (the stages' logs go to "
        "OUT/logs/stages/)",
    )
    s.add_argument(
        "--until",
        metavar="STAGE",
        default=None,
        help="run only STAGE and the stages it needs, then stop (e.g. 'backbone': the data splits, the "
        "vision tower and the backbone; keys as --list-stages prints them); a rerun resumes",
    )
    s.add_argument(
        "--list-stages", action="store_true", help="print the study's stages (key, title) and exit; writes nothing"
    )
    s.add_argument("--run-stage", default=None, help=argparse.SUPPRESS)  # a --jobs worker: one stage
    s.add_argument("--stage-summary", default=None, help=argparse.SUPPRESS)
    s.set_defaults(func=cmd_reproduce)
