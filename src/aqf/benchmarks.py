"""``aqf bench all``: every benchmark of the project in one run and one JSON (the README's
performance table is made from it). Each part is the same code as its own command (``aqf sim
bench``, ``aqf data bench``, ``aqf bench backbone | train | inference``) plus the serving hop
(:mod:`aqf.serve.bench`); ``quick`` shrinks the sample counts for a first look."""

from __future__ import annotations

import time

from aqf.errors import AQFError

PARTS = ("sim", "data", "backbone", "train", "inference", "serve")


def _targets() -> dict[str, dict]:
    from aqf.data.bench import TARGETS as data
    from aqf.eval.bench import TARGETS as inference
    from aqf.model.bench import TARGETS as backbone
    from aqf.serve.bench import TARGETS as serve
    from aqf.sim.bench import TARGETS as sim
    from aqf.train.bench import TARGETS as train

    return {"sim": sim, "data": data, "backbone": backbone, "train": train, "inference": inference, "serve": serve}


def _runner(part: str, cfg, checkpoints: list[str], quick: bool):
    if part == "sim":
        from aqf.sim.bench import run_bench

        return lambda: run_bench(cfg.sim, frames=100 if quick else 300, scenes=4 if quick else 10, seed=cfg.seed)
    if part == "data":
        from aqf.data.bench import run_bench

        return lambda: run_bench(cfg, episodes=8 if quick else 64, seed=cfg.seed)
    if part == "backbone":
        from aqf.model.bench import run_bench

        return lambda: run_bench(cfg, steps=3 if quick else 10)
    if part == "train":
        from aqf.train.bench import run_bench
        from aqf.train.bench_variants import VARIANTS

        return lambda: run_bench(cfg, steps=2 if quick else 6, variants=() if quick else VARIANTS)
    if part == "inference":
        from aqf.eval.bench import run_bench

        return lambda: run_bench(
            cfg,
            checkpoints,
            episodes=2 if quick else 8,
            envs=2 if quick else 8,
            single_env_steps=8 if quick else 40,
            variants=not quick,
            compile=not quick,
            repeats=1 if quick else 3,
        )
    from aqf.serve.bench import run_bench

    return lambda: run_bench(
        cfg, checkpoints[-1] if checkpoints else None, requests=5 if quick else 30, compile=not quick
    )


def run_all(
    cfg, parts: list[str] | None = None, checkpoints: list[str] | None = None, quick: bool = False, echo=print
) -> dict:
    """``{"machine": ..., "preset": ..., PART: result, "seconds": {PART: s}}``."""
    from aqf.machine import hardware

    parts = list(parts or PARTS)
    bad = [p for p in parts if p not in PARTS]
    if bad:
        raise AQFError(f"unknown benchmark part(s) {', '.join(bad)} (choose from {', '.join(PARTS)})")
    out: dict = {"machine": hardware(), "preset": cfg.preset, "quick": quick, "seconds": {}}
    for i, part in enumerate(parts):
        echo(f"[{i + 1}/{len(parts)}] {part} benchmark ...")
        t0 = time.time()
        out[part] = _runner(part, cfg, list(checkpoints or []), quick)()
        out["seconds"][part] = round(time.time() - t0, 1)
    return out


def summary_rows(res: dict) -> list[tuple[str, str, str, str]]:
    """(part, metric, value, target) rows of every float result."""
    targets = _targets()
    rows = []
    for part in PARTS:
        r = res.get(part)
        if not isinstance(r, dict):
            continue
        for k, v in r.items():
            if isinstance(v, float):
                t = targets[part].get(k)
                met = r.get("targets_met", {}).get(k)
                rows.append((part, k, f"{v:.2f}", f"{t[0]} {t[1]:g} ({'met' if met else 'NOT met'})" if t else ""))
    return rows


def cmd_bench_all(args) -> int:
    import json
    from pathlib import Path

    from aqf.cli_args import config_from_args
    from aqf.io import atomic_write_json, ensure_writable_dir

    cfg = config_from_args(args)
    parts = args.parts.split(",") if args.parts else None
    if args.json:
        ensure_writable_dir(Path(args.json).parent)
    res = run_all(cfg, parts, args.checkpoint, args.quick)
    for part, k, v, t in summary_rows(res):
        print(f"{part:10s} {k:40s} {v:>10s}  {t}")
    m = res["machine"]
    print(
        f"machine: {m['cpu']}, {m['cores']} cores, accelerator {m['accelerator']}; "
        f"total {sum(res['seconds'].values()):.0f} s"
    )
    if args.json:
        atomic_write_json(args.json, res)
        print(f"wrote {args.json}")
        print(json.dumps(res))
    return 0


def register_bench(bsub) -> None:
    from aqf.cli_args import add_config_args, add_json_arg

    s = bsub.add_parser("all", help="every benchmark (sim, data, backbone, train, inference, serve) into one JSON")
    add_config_args(s)
    s.add_argument("--parts", default=None, help=f"comma list of {', '.join(PARTS)} (default all)")
    s.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="CKPT",
        help="trained policies for the inference and serve parts (default: untrained tiny models)",
    )
    s.add_argument("--quick", action="store_true", help="fewer frames, episodes and steps (a first look, noisier)")
    add_json_arg(s, "runs/bench/all.json")
    s.set_defaults(func=cmd_bench_all)


__all__ = ["PARTS", "run_all", "summary_rows", "register_bench"]
