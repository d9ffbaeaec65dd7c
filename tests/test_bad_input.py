"""The catalogue of bad input: each case goes through the real CLI entry point and must end with a
non-zero exit code, one error line naming the problem (no traceback), and no output left behind that
would block a corrected re-run. Full and read-only disks are small tmpfs mounts (root only; skipped
elsewhere); after a full disk grows, the same command must finish. Add a case here whenever a bad
input is found."""

from __future__ import annotations

import contextlib
import fcntl
import importlib.util
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

from aqf.cli import main
from aqf.config import load_config
from aqf.data.generate import generate_split
from small import SMALL_DATA, SMALL_MODEL, save_small_policy


@dataclass(frozen=True)
class Case:
    name: str
    argv: Callable[[dict], list[str]]  # built from the fixture paths
    message: str  # what the error line must say
    leaves_nothing: str | None = None  # a path key that must not exist afterwards
    untouched: str | None = None  # a path key whose folder listing must not change
    disk: str | None = None  # "full:SIZE" or "ro": p["disk"] is a tmpfs of that kind
    rerun_after_space: bool = False  # with disk full: after the disk grows, the same command succeeds


CASES = [
    Case(
        "port out of range",
        lambda p: ["serve", "--checkpoint", p["policy"], "--port", "99999"],
        "must be a port in 0..65535",
    ),
    Case(
        "infinite message size",
        lambda p: ["serve", "--checkpoint", p["policy"], "--max-message-mb", "inf"],
        "must be a finite number",
    ),
    Case(
        "truncated action weights (serve)",
        lambda p: ["serve", "--checkpoint", p["bad_action"]],
        "action.safetensors' is corrupt or truncated",
    ),
    Case(
        "truncated backbone weights (serve)",
        lambda p: ["serve", "--checkpoint", p["bad_backbone"]],
        "its weights cannot be read",
    ),
    Case(
        "truncated action weights (eval)",
        lambda p: ["eval", "closed-loop", "--checkpoint", p["bad_action"], "--out", p["out"]],
        "is corrupt or truncated",
        "out",
    ),
    Case(
        "client output folder cannot be made",
        lambda p: ["client", "--out", "/proc/aqf-test/x.json", "--url", "ws://127.0.0.1:1"],
        "'/proc/aqf-test' cannot be created",
    ),
    Case(
        "client output not writable",
        lambda p: ["client", "--out", "/proc/aqf-test.json", "--url", "ws://127.0.0.1:1"],
        "'/proc/aqf-test.json' cannot be written",
    ),
    Case(
        "client output is a folder",
        lambda p: ["client", "--out", p["tmp"], "--url", "ws://127.0.0.1:1"],
        "is a directory",
    ),
    Case(
        "token file missing",
        lambda p: ["serve", "--checkpoint", p["policy"], "--token-file", p["missing"]],
        "cannot be read",
    ),
    Case(
        "token and token file",
        lambda p: ["serve", "--checkpoint", p["policy"], "--token-file", p["token"], "--token", "s3cret-token"],
        "not both",
    ),
    Case(
        "public address without token",
        lambda p: ["serve", "--checkpoint", p["policy"], "--host", "0.0.0.0"],
        "requires a shared token",
    ),
    Case("zero torch threads", lambda p: ["serve", "--checkpoint", p["policy"], "--torch-threads", "0"], "must be"),
    Case("client url scheme", lambda p: ["client", "--url", "http://localhost:1"], "must start with ws://"),
    Case(
        "negative seed",
        lambda p: ["sim", "render", "--seed", "-5", "--out", p["out"]],
        "must be a seed in 0..4294967295",
        "out",
    ),
    Case(
        "cuda without cuda",
        lambda p: ["eval", "closed-loop", "--checkpoint", p["policy"], "--out", p["out"], "--device", "cuda"],
        "no CUDA device",
        "out",
    ),
    Case(
        "unknown device",
        lambda p: ["eval", "closed-loop", "--checkpoint", p["policy"], "--out", p["out"], "--device", "tpu"],
        "expected cpu, cuda or cuda:N",
        "out",
    ),
    Case("duplicate YAML key", lambda p: ["config", "show", "--preset", p["dup_yaml"]], "key 'seed' appears twice"),
    Case("non-UTF-8 YAML", lambda p: ["config", "show", "--preset", p["latin_yaml"]], "is not UTF-8 text"),
    Case("broken YAML", lambda p: ["config", "show", "--preset", p["broken_yaml"]], "is not valid YAML"),
    Case("unknown preset", lambda p: ["config", "show", "--preset", "tinyy"], "did you mean 'tiny'"),
    Case("unknown config key", lambda p: ["config", "show", "--set", "sim.nonsense=1"], "nonsense"),
    Case("unknown tracker", lambda p: ["config", "show", "--set", "train.report_to=[comet]"], "unknown tracker"),
    Case(
        "hidden layer beyond the backbone",
        lambda p: [
            "train",
            "policy",
            "--data",
            p["data"],
            "--out",
            p["out"],
            "--steps",
            "1",
            "--set",
            "backbone.hidden_layer=99",
            *p["small_model"],
        ],
        "backbone.hidden_layer = 99 does not exist",
        "out",
    ),
    Case(
        "training run into a dataset folder",
        lambda p: ["train", "policy", "--data", p["data"], "--out", p["data"], "--steps", "1", *p["small_model"]],
        "holds a dataset, not a training run",
        untouched="data",
    ),
    Case(
        "data generate into an impossible path",
        lambda p: ["data", "generate", "--split", "train", "--episodes", "1", "--out", "/proc/aqf-test-data"],
        "cannot be created",
    ),
    Case(
        "build-tiny onto a file",
        lambda p: ["backbone", "build-tiny", "--out", p["token"]],
        "exists and is not a directory",
    ),
    Case(
        "unknown DeepSpeed config",
        lambda p: ["train", "policy", "--data", p["tmp"], "--out", p["out"], "--deepspeed", "zero9"],
        "shipped: zero2",
        "out",
    ),
    Case(
        "tracker named twice",
        lambda p: ["config", "show", "--set", "train.report_to=[tensorboard, tensorboard]"],
        "names a tracker twice",
    ),
    Case(
        "none beside a tracker",
        lambda p: ["config", "show", "--set", "train.report_to=[none, tensorboard]"],
        "'none' cannot be combined",
    ),
]
FAST_EVAL = [
    "--set",
    "eval.closed_loop.episodes=1",
    "--set",
    "eval.closed_loop.max_control_steps=2",
    "--set",
    "eval.closed_loop.scenarios=[door_obstacle]",
    "--set",
    "eval.closed_loop.max_new_tokens=5",
    "--set",
    "eval.closed_loop.num_samples=3",
    "--set",
    "eval.closed_loop.baselines=false",
    "--instructions",
    "given",
    "--no-progress",
]
SMALL_GEN = [
    "--split",
    "train",
    "--episodes",
    "4",
    "--workers",
    "1",
    "--quiet",
    *sum((["--set", s] for s in SMALL_DATA), []),
]
CASES += [
    # a full or read-only disk: one line naming it, and a re-run after freeing space resumes
    Case(
        "build-tiny on a full disk",
        lambda p: ["backbone", "build-tiny", "--out", p["disk"] + "/bb"],
        "no space left on the device",
        leaves_nothing="disk_bb",
        disk="full:2m",
    ),
    Case(
        "build-tiny on a read-only disk",
        lambda p: ["backbone", "build-tiny", "--out", p["disk"] + "/bb"],
        "is not writable",
        disk="ro",
    ),
    Case(
        "data generate on a full disk",
        lambda p: ["data", "generate", *SMALL_GEN, "--out", p["disk"] + "/d"],
        "no space left on the device",
        disk="full:96k",
        rerun_after_space=True,
    ),
    Case(
        "data generate on a read-only disk",
        lambda p: ["data", "generate", *SMALL_GEN, "--out", p["disk"] + "/d"],
        "Read-only file system",
        disk="ro",
    ),
    Case(
        "train policy on a full disk",
        lambda p: [
            "train",
            "policy",
            "--data",
            p["data"],
            "--out",
            p["disk"] + "/run",
            "--steps",
            "4",
            *p["small_model"],
        ],
        "no space left on the device",
        disk="full:2m",
        rerun_after_space=True,
    ),
    Case(
        "train policy on a read-only disk",
        lambda p: [
            "train",
            "policy",
            "--data",
            p["data"],
            "--out",
            p["disk"] + "/run",
            "--steps",
            "1",
            *p["small_model"],
        ],
        "Read-only file system",
        disk="ro",
    ),
    Case(
        "eval on a full disk",
        lambda p: ["eval", "closed-loop", "--checkpoint", p["policy"], "--out", p["disk"] + "/ev", *FAST_EVAL],
        "no space left on the device",
        disk="full:64k",
        rerun_after_space=True,
    ),
    Case(
        "eval on a read-only disk",
        lambda p: ["eval", "closed-loop", "--checkpoint", p["policy"], "--out", p["disk"] + "/ev", *FAST_EVAL],
        "Read-only file system",
        disk="ro",
    ),
    # more refusals before any work
    Case(
        "too many episodes",
        lambda p: ["data", "generate", "--split", "train", "--episodes", "100000000", "--out", p["out"]],
        "must be in 1..10000000",
        "out",
    ),
    Case(
        "unknown split",
        lambda p: ["data", "generate", "--split", "test", "--episodes", "1", "--out", p["out"]],
        "unknown split 'test'",
        "out",
    ),
    Case(
        "second writer into one data folder",
        lambda p: ["data", "generate", *SMALL_GEN, "--out", p["locked"]],
        "is being written by another process",
        untouched="locked",
    ),
    Case(
        "verify a corrupted dataset",
        lambda p: ["data", "verify", p["corrupt_data"]],
        "does not match its recorded checksum",
    ),
    Case("verify a folder that is no dataset", lambda p: ["data", "verify", p["tmp"]], "holds no assembled dataset"),
    Case(
        "train on a missing dataset",
        lambda p: ["train", "policy", "--data", p["missing"], "--out", p["out"], "--steps", "1"],
        "does not exist",
        "out",
    ),
    Case("serve a missing checkpoint", lambda p: ["serve", "--checkpoint", p["missing"]], "is not a directory"),
    Case("negative config seed", lambda p: ["config", "show", "--set", "seed=-1"], "seed must be in 0..4294967295"),
    Case(
        "unknown closed-loop domain",
        lambda p: ["client", "--url", "ws://127.0.0.1:1", "--domain", "mars"],
        "eval.closed_loop.domain must be one of train, shifted, randomized",
    ),
    Case(
        "missing DeepSpeed file",
        lambda p: [
            "train",
            "policy",
            "--data",
            p["data"],
            "--out",
            p["out"],
            "--deepspeed",
            p["missing"] + ".json",
            *p["small_model"],
        ],
        "missing.txt.json",
        "out",
    ),
    Case(
        "truncated backbone weights (eval)",
        lambda p: ["eval", "closed-loop", "--checkpoint", p["bad_backbone"], "--out", p["out"]],
        "its weights cannot be read",
        "out",
    ),
    Case(
        "zero training steps",
        lambda p: ["train", "backbone", "--data", p["data"], "--out", p["out"], "--steps", "0"],
        "must be >= 1, got 0",
        "out",
    ),
]
if importlib.util.find_spec("wandb") is None:
    CASES.append(
        Case(
            "tracker not installed",
            lambda p: ["train", "policy", "--data", p["tmp"], "--out", p["out"], "--set", "train.report_to=[wandb]"],
            "wandb, which is not installed",
            "out",
        )
    )


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    policy = save_small_policy(root / "run" / "policy", [])
    bad_action = root / "bad_action" / "policy"
    shutil.copytree(policy, bad_action)
    with open(bad_action / "action.safetensors", "r+b") as f:
        f.truncate(1000)
    bad_backbone = root / "bad_backbone" / "policy"
    shutil.copytree(policy, bad_backbone)
    with open(bad_backbone / "backbone" / "model.safetensors", "r+b") as f:
        f.truncate(5000)
    (root / "tok.txt").write_text("s3cret-token\n")
    (root / "dup.yaml").write_text("seed: 1\nseed: 2\n")
    (root / "latin.yaml").write_bytes(b"seed: 1\n# caf\xe9\n")
    (root / "broken.yaml").write_text("a: [1, 2\n")
    data = root / "data"
    generate_split("train", 2, data, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    corrupt = root / "corrupt_data"
    shutil.copytree(data, corrupt)
    arrow = next(corrupt.glob("data-*.arrow"))
    raw = bytearray(arrow.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # one flipped byte in the middle of the rows
    arrow.write_bytes(bytes(raw))
    (root / "locked").mkdir()
    small_model = [a for kv in SMALL_MODEL for a in ("--set", kv)]
    return {
        "data": str(data),
        "small_model": small_model,
        "policy": str(policy),
        "bad_action": str(bad_action),
        "bad_backbone": str(bad_backbone),
        "token": str(root / "tok.txt"),
        "missing": str(root / "missing.txt"),
        "dup_yaml": str(root / "dup.yaml"),
        "latin_yaml": str(root / "latin.yaml"),
        "broken_yaml": str(root / "broken.yaml"),
        "tmp": str(root),
        "root": root,
        "corrupt_data": str(corrupt),
        "locked": str(root / "locked"),
    }


def _run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own refusals
        return int(exc.code or 0)


@contextlib.contextmanager
def _small_disk(where: Path, kind: str):
    """A tmpfs at ``where``: ``full:SIZE`` (a few pages that fill up) or ``ro`` (read-only)."""
    where.mkdir()
    opts = "ro,size=1m" if kind == "ro" else f"size={kind.split(':')[1]}"
    got = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True, text=True)
    if got.returncode != 0:
        pytest.skip(f"mounting a small tmpfs needs root: {got.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


@contextlib.contextmanager
def _held_lock(folder: str):
    """Another process's writer lock on ``folder`` (held here, as a concurrent `data generate` would)."""
    from aqf.data.integrity import LOCK_FILE

    with open(Path(folder) / LOCK_FILE, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        yield


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_is_one_clear_error_and_leaves_nothing_behind(case, paths, tmp_path, capsys):
    p = {
        **paths,
        "out": str(tmp_path / "out"),
        "disk": str(tmp_path / "disk"),
        "disk_bb": str(tmp_path / "disk" / "bb"),
    }
    with contextlib.ExitStack() as stack:
        if case.disk:
            stack.enter_context(_small_disk(tmp_path / "disk", case.disk))
        if case.name == "second writer into one data folder":
            stack.enter_context(_held_lock(p["locked"]))
        before = sorted(x.name for x in Path(p[case.untouched]).iterdir()) if case.untouched else None
        rc = _run(case.argv(p))
        err = capsys.readouterr().err
        assert rc != 0, err
        assert "Traceback" not in err, err
        error_lines = [line for line in err.splitlines() if "error:" in line]
        assert len(error_lines) == 1, err
        assert case.message in error_lines[0], err
        if case.leaves_nothing:
            assert not Path(p[case.leaves_nothing]).exists(), f"{case.leaves_nothing} was left behind"
        if case.untouched:
            assert sorted(x.name for x in Path(p[case.untouched]).iterdir()) == before, f"{case.untouched} was changed"
        if case.rerun_after_space:  # the disk grows; the same command now finishes from what is there
            subprocess.run(["mount", "-o", "remount,size=256m", str(tmp_path / "disk")], check=True)
            rc = _run(case.argv(p))
            assert rc == 0, capsys.readouterr().err
