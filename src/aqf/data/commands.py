"""``aqf data`` commands: generate, inspect, verify, import-habitat, export-lerobot, bench."""

from __future__ import annotations

from pathlib import Path

from aqf.cli_args import (
    add_command_group,
    add_config_args,
    add_json_arg,
    bench_command,
    config_from_args,
    positive_float,
    positive_int,
    seed_int,
)


def cmd_generate(args) -> int:
    from aqf.data.generate import check_split, generate_split

    cfg = config_from_args(args)
    check_split(args.split)
    res = generate_split(
        args.split, args.episodes, args.out, cfg, workers=args.workers, seed=args.seed, show_progress=not args.quiet
    )
    if res.already_complete:
        print(f"{res.root} is already complete ({res.rows} rows); nothing to do")
    else:
        print(
            f"wrote {res.rows} samples to {res.root} in {res.seconds:.1f} s "
            f"({res.shards_written} shards written, {res.shards_skipped} already done); card: {res.root / 'README.md'}"
        )
    return 0


def cmd_verify(args) -> int:
    """Every check a dataset can have: recorded checksums, schema, actions in range, every image decoded."""
    from tqdm import tqdm

    from aqf.data.integrity import check_images
    from aqf.data.store import load_dataset_dir

    table, manifest = load_dataset_dir(args.dir, max_abs_action=args.max_abs_action)
    sums = (manifest or {}).get("checksums")
    with tqdm(total=len(table), unit="img", desc="decode images", disable=args.no_progress) as bar:
        n = check_images(table, f"dataset '{args.dir}'", progress=bar.update)
    print(
        f"dataset {args.dir}: OK - {n} rows; checksums of {len(sums)} data file(s) verified"
        if sums
        else f"dataset {args.dir}: OK - {n} rows; no checksums recorded (written before they existed), schema, "
        "actions and images checked"
    )
    print(f"  schema matches, actions within [-{args.max_abs_action:g}, {args.max_abs_action:g}], every image decodes")
    return 0


def cmd_inspect(args) -> int:
    from aqf.data.card import label_stats, rare_templates, save_grid
    from aqf.data.grammar import TEMPLATES
    from aqf.data.semantics import DIRECTIONS
    from aqf.data.store import load_dataset_dir

    table, manifest = load_dataset_dir(args.dir)
    st = label_stats(table)
    n = max(1, st["rows"])
    ident = (manifest or {}).get("identity", {})
    print(
        f"dataset {args.dir}: {st['rows']} rows, {st['episodes']} episodes, {st['scenes']} scenes"
        + (f", split {ident.get('split')}, domain {ident.get('domain')}" if ident else "")
    )
    print(
        f"sample kinds {dict(sorted(st['sample_kind'].items()))}; "
        f"label sources {dict(sorted(st['label_source'].items()))}"
    )
    print(f"valid action steps {100 * st['valid_step_fraction']:.1f}%; rows without a valid step {st['fully_padded']}")
    print(f"\n{'template':14s} {'rows':>6s} {'share':>7s}")
    for t in TEMPLATES:
        c = st["template"].get(t, 0)
        print(f"{t:14s} {c:6d} {100 * c / n:6.1f}%")
    print(f"\n{'direction':14s} {'rows':>6s} {'share':>7s}")
    for d in DIRECTIONS + ("unresolved",):
        c = st["direction"].get(d, 0)
        if c or d in DIRECTIONS:
            print(f"{d:14s} {c:6d} {100 * c / n:6.1f}%")
    ev = st.get("evidence")
    if ev:
        print(
            f"\ngoal visible in {100 * ev['goal_visible_share']:.1f}% of the rows; label/evidence agreement "
            f"{100 * ev['label_evidence_agreement']:.1f}% ({ev['lateral_goal_visible_rows']} rows); majority direction "
            f"{ev['majority_direction']} {100 * ev['majority_direction_share']:.1f}%; perception rule "
            f"{100 * ev['perception_rule_accuracy']:.1f}%"
        )
    rare = rare_templates(st)
    if rare:
        print("\ntemplates under 3%: " + ", ".join(f"{t} ({100 * s:.1f}%)" for t, s in rare))
    out = Path(args.out) if args.out else Path(args.dir) / "inspect-samples.png"
    save_grid(table, out, n=args.samples, seed=args.seed)
    print(f"\nwrote the sample grid to {out}")
    return 0


def cmd_import_habitat(args) -> int:
    from aqf.data.generate import check_split
    from aqf.data.habitat_import import import_habitat

    cfg = config_from_args(args)
    check_split(args.split)
    n, stats = import_habitat(
        args.src, args.out, cfg, split=args.split, step_dt=args.step_dt, show_progress=not args.quiet
    )
    if stats.get("already_complete"):
        print(f"{args.out} is already complete ({n} rows); nothing to do")
    else:
        print(
            f"imported {n} samples into {args.out} ({stats['episodes_without_trajectory']} of "
            f"{stats['source_episodes']} episodes had no trajectory)"
        )
    return 0


def cmd_export_lerobot(args) -> int:
    from tqdm import tqdm

    from aqf.data.lerobot_export import export_lerobot

    with tqdm(unit="row", desc="export", disable=args.quiet, dynamic_ncols=True) as bar:
        s = export_lerobot(args.dir, args.out, fps=args.fps, force=args.force, progress=bar.update)
    print(
        f"wrote LeRobot v3.0 dataset {args.out}: {s['episodes']} episodes ({s['recovery_episodes']} recovery), "
        f"{s['frames']} frames, {s['tasks']} tasks at {s['fps']} fps"
    )
    return 0


def cmd_bench(args) -> int:
    from aqf.data.bench import TARGETS, run_bench

    cfg = config_from_args(args)
    return bench_command(
        args, TARGETS, lambda: run_bench(cfg, episodes=args.episodes, workers=args.workers, seed=cfg.seed)
    )


def register(sub) -> None:
    dsub = add_command_group(
        sub, "data", "training data: generate, inspect, verify, import-habitat, export-lerobot, bench"
    )

    s = dsub.add_parser("generate", help="generate a sample dataset (Hugging Face datasets, sharded, resumable)")
    add_config_args(s)
    s.add_argument("--split", required=True, help="train, val (train domain, other scenes) or shifted")
    s.add_argument("--episodes", type=positive_int, required=True, help="ObjectNav episodes to sample")
    s.add_argument("--workers", type=positive_int, default=None, help="processes (default data.dataset.workers)")
    s.add_argument("--seed", type=seed_int, default=None, help="generator seed (default: config seed)")
    s.add_argument("--out", required=True, help="dataset directory (re-running resumes it)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_generate)

    s = dsub.add_parser("inspect", help="print dataset statistics and write a sample grid")
    s.add_argument("dir", help="dataset directory")
    s.add_argument("--out", default=None, help="grid PNG path (default DIR/inspect-samples.png)")
    s.add_argument("--samples", type=positive_int, default=12)
    s.add_argument("--seed", type=seed_int, default=0)
    s.set_defaults(func=cmd_inspect)

    s = dsub.add_parser("verify", help="check a dataset: checksums, schema, action ranges, every image")
    s.add_argument("dir", help="dataset directory")
    s.add_argument(
        "--max-abs-action",
        type=positive_float,
        default=10.0,
        help="largest accepted |action value| in metres (default 10)",
    )
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=cmd_verify)

    s = dsub.add_parser("import-habitat", help="convert recorded Habitat ObjectNav trajectories into a dataset")
    add_config_args(s)
    s.add_argument("src", help="directory with episodes.json.gz and trajectories/<episode_id>/{rgb/,poses.json}")
    s.add_argument("--out", required=True, help="dataset directory")
    s.add_argument("--split", default="train", help="split recorded in the rows: train, val or shifted (default train)")
    s.add_argument(
        "--step-dt",
        type=positive_float,
        default=0.5,
        help="seconds per recorded step when poses.json has no time_s (default 0.5)",
    )
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_import_habitat)

    s = dsub.add_parser("export-lerobot", help="write a dataset as a LeRobotDataset v3.0 folder (image features)")
    s.add_argument("dir", help="dataset directory (made by aqf data generate or import-habitat)")
    s.add_argument(
        "--out", required=True, help="LeRobot dataset folder to write (open with LeRobotDataset(id, root=OUT))"
    )
    s.add_argument(
        "--fps", type=positive_int, default=None, help="frame rate (default 1 / data.sampling.sample_every_s)"
    )
    s.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_export_lerobot)

    s = dsub.add_parser("bench", help="measure samples/s end to end and labels/s")
    add_config_args(s)
    add_json_arg(s, "runs/bench/data_bench.json")
    s.add_argument(
        "--episodes",
        type=positive_int,
        default=64,
        help="episodes of the measured generation (default 64, about 1.6k samples)",
    )
    s.add_argument("--workers", type=positive_int, default=None)
    s.set_defaults(func=cmd_bench)
