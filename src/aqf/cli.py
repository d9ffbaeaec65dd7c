"""``aqf`` command line. Every command takes ``--preset`` (a preset shipped in aqf/configs/ or a YAML
path) and any number of ``--set key.path=value`` overrides; errors are one line on stderr with exit
code 2 (1 for a full or read-only disk). Each package registers its own command group
(``aqf.sim.commands``, ``aqf.data.commands``, ...)."""

from __future__ import annotations

import argparse
import sys

from aqf import __version__
from aqf.cli_args import add_command_group
from aqf.cli_args import add_config_args as _add_config_args
from aqf.cli_args import config_from_args as _cfg
from aqf.errors import AQFError


# ---------------------------------------------------------------------------- commands
def cmd_config_list(args) -> int:
    from aqf.config import config_dir, list_presets

    print(f"presets in {config_dir()}:")
    for name in list_presets():
        print(f"  {name}")
    return 0


def cmd_config_show(args) -> int:
    from aqf.typed_config import dump_yaml

    print(dump_yaml(_cfg(args)), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aqf", description="Action QFormer VLA navigation framework.")
    p.add_argument("--version", action="version", version=f"aqf {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    csub = add_command_group(sub, "config", "inspect configuration presets")
    s = csub.add_parser("show", help="print the resolved config (preset + overrides) as YAML")
    _add_config_args(s)
    s.set_defaults(func=cmd_config_show)
    s = csub.add_parser("list", help="list the presets that --preset NAME finds")
    s.set_defaults(func=cmd_config_list)

    from aqf.sim.commands import register as register_sim

    register_sim(sub)
    from aqf.data.commands import register as register_data
    from aqf.model.commands import register as register_backbone
    from aqf.model.commands import register_bench, register_train, register_train_vision
    from aqf.model.policy_commands import register as register_policy
    from aqf.train.commands import register_bench as register_train_bench
    from aqf.train.commands import register_train as register_policy_train

    register_data(sub)
    register_backbone(sub)
    register_policy(sub)
    tsub = add_command_group(
        sub,
        "train",
        "training stages: vision (the tiny vision tower's dense pretraining), backbone (vision-language "
        "pretraining), policy (joint language-action training)",
    )
    register_train_vision(tsub)
    register_train(tsub)
    register_policy_train(tsub)
    from aqf.train.commands import register_probe

    register_probe(sub)
    bnsub = add_command_group(
        sub,
        "bench",
        "benchmarks that print numbers: backbone, train, inference (sim and data: `aqf sim bench`, `aqf data bench`)",
    )
    register_bench(bnsub)
    register_train_bench(bnsub)
    from aqf.eval.commands import register as register_eval
    from aqf.eval.commands import register_bench as register_inference_bench

    register_inference_bench(bnsub)
    from aqf.benchmarks import register_bench as register_bench_all

    register_bench_all(bnsub)
    register_eval(sub)
    from aqf.analysis.commands import register as register_analysis

    register_analysis(sub)

    from aqf.reproduce.commands import register as register_reproduce

    register_reproduce(sub)
    from aqf.serve.commands import register as register_serve

    register_serve(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    import os
    import shlex

    # offline from the start (rule: nothing is downloaded at run time), before any command imports
    # huggingface_hub, which reads these once: set later, a saved tokenizer config would record
    # local_files_only differently depending on which stage a process happened to start with
    for var in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE"):
        os.environ.setdefault(var, "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    # how this command was called, for the results files that record the command that made them
    args.command_line = "aqf " + shlex.join(sys.argv[1:] if argv is None else list(argv))
    try:
        return int(args.func(args) or 0)
    except AQFError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from aqf.errors import disk_error_message

        message = disk_error_message(exc)
        if message is None:
            raise
        print(f"error: {message}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
