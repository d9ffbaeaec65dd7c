"""Argument helpers shared by every ``aqf`` command group."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--preset",
        default="tiny",
        help="a shipped preset name (tiny, study, paper; see aqf config list) or a YAML path",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set sim.camera.width=128 (repeatable)",
    )
    p.add_argument(
        "--backbone",
        default=None,
        metavar="PATH",
        help="a local Qwen2.5-VL checkpoint folder to use instead of the tiny backbone "
        "(same as --set backbone.source=PATH)",
    )


def add_command_group(sub, name: str, help: str):
    """``aqf NAME SUBCOMMAND ...``: a command group whose subcommand is required."""
    group = sub.add_parser(name, help=help)
    inner = group.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
    inner.required = True
    return inner


def add_json_arg(p: argparse.ArgumentParser, default_path: str) -> None:
    """``--json [PATH]`` of the benchmark commands (see :func:`bench_command`)."""
    p.add_argument(
        "--json",
        nargs="?",
        const=default_path,
        default=None,
        help=f"write the numbers as JSON (default path {default_path}) and print them as one JSON line",
    )


def config_from_args(args):
    from aqf.config import load_config

    overrides = list(args.overrides)
    if getattr(args, "backbone", None):
        overrides.append(f"backbone.source={args.backbone}")
    return load_config(args.preset, overrides)


def print_bench(res: dict, targets: dict) -> None:
    """Prints a benchmark result as aligned rows, with each target and whether it was met."""
    for k, v in res.items():
        if isinstance(v, float):
            tgt = targets.get(k)
            note = f"   (target {tgt[0]} {tgt[1]:g}: {'met' if res['targets_met'][k] else 'NOT met'})" if tgt else ""
            print(f"{k:32s} {v:10.2f}{note}")
        elif not isinstance(v, dict):
            print(f"{k:32s} {v}")


def bench_command(args, targets: dict, run) -> int:
    """Runs a benchmark (``run()`` returns its result dict), prints it and, with ``--json [PATH]``,
    writes it atomically and prints it as one JSON line."""
    from aqf.io import atomic_write_json, ensure_writable_dir

    if args.json:
        ensure_writable_dir(Path(args.json).parent)
    res = run()
    print_bench(res, targets)
    if args.json:
        atomic_write_json(args.json, res)
        print(f"wrote {args.json}")
        print(json.dumps(res))
    return 0


def _int_in(text: str, lo: int, hi: int | None, what: str, bounds: str) -> int:
    """``text`` as an integer in ``lo..hi`` (``hi`` None: unbounded), else an argparse error."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got '{text}'") from None
    if v < lo or (hi is not None and v > hi):
        raise argparse.ArgumentTypeError(f"must be {bounds}, got {v}")
    return v


def positive_int(text: str) -> int:
    """argparse ``type`` for counts: an integer >= 1 (argparse names the option in its error)."""
    return _int_in(text, 1, None, "an integer", ">= 1")


def positive_float(text: str) -> float:
    """argparse ``type`` for durations and rates: a number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {v}")
    if v == float("inf"):
        raise argparse.ArgumentTypeError("must be a finite number, got inf")
    return v


MAX_SEED = 2**32 - 1  # numpy's SeedSequence entropy range the generators are built from


def seed_int(text: str) -> int:
    """argparse ``type`` for a generator seed: an integer in 0..2**32-1."""
    return _int_in(text, 0, MAX_SEED, "an integer seed", f"a seed in 0..{MAX_SEED}")


def torch_device(text: str) -> str:
    """argparse ``type`` for ``--device``: ``cpu``, ``cuda`` or ``cuda:N``, checked against this machine."""
    import re

    if text == "cpu":
        return text
    m = re.fullmatch(r"cuda(?::(\d+))?", text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected cpu, cuda or cuda:N, got '{text}'")
    import torch

    if not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(f"'{text}' was asked for but this machine has no CUDA device (use cpu)")
    if m.group(1) is not None and int(m.group(1)) >= torch.cuda.device_count():
        raise argparse.ArgumentTypeError(f"'{text}': this machine has {torch.cuda.device_count()} CUDA device(s)")
    return text


def port_number(text: str) -> int:
    """argparse ``type`` for a TCP port: 0 (any free port) to 65535."""
    return _int_in(text, 0, 65535, "a port number", "a port in 0..65535")


def positive_int_list(text: str) -> list[int]:
    """argparse ``type`` for a comma list of counts, e.g. ``1,2,4,10``."""
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma list of integers, got '{text}'")
    return [positive_int(x) for x in items]
