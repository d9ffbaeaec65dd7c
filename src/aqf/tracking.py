"""Experiment trackers: TensorBoard (default), Weights & Biases and MLflow when installed.

``train.report_to`` (a list) names them. The trainers hand it to the Hugging Face ``Trainer``
(whose callbacks do the per-step logging); evaluation and ``aqf reproduce`` log their summary
numbers through :func:`log_summary` to the same trackers.

Offline by default, as the rest of the project: when unset, ``WANDB_MODE`` is ``offline``,
``WANDB_DIR`` is the run folder's ``logs/``, and ``MLFLOW_TRACKING_URI`` is a file store in the
run folder (``mlruns/``). Values the user set in the environment are always respected
(``WANDB_MODE=online``, a remote MLflow server, ...).
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import sys
from pathlib import Path
from typing import Iterator

from aqf.errors import ConfigError

TRACKERS = ("tensorboard", "wandb", "mlflow")
PROJECT = "action-qformer"
INSTALL_HINT = {"tensorboard": "pip install tensorboard", "wandb": "pip install wandb", "mlflow": "pip install mlflow"}


class TrackerError(ConfigError):
    """A tracker name that is unknown or not installed."""


def check_names(report_to: list[str]) -> list[str]:
    """Validates tracker names (``[]`` or ``["none"]``: no tracker); returns the list to use."""
    if isinstance(report_to, str):
        report_to = [report_to]
    names = [str(n) for n in report_to]
    if names == ["none"]:
        return []
    if "none" in names:
        raise TrackerError(f"train.report_to: 'none' cannot be combined with trackers, got {names}")
    bad = [n for n in names if n not in TRACKERS]
    if bad:
        raise TrackerError(
            f"train.report_to has unknown tracker(s) {', '.join(bad)} (choose from {', '.join(TRACKERS)}, or none)"
        )
    if len(set(names)) != len(names):
        raise TrackerError(f"train.report_to names a tracker twice: {names}")
    return names


def _installed(name: str) -> bool:
    if name in sys.modules:
        return True
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def check_installed(report_to: list[str]) -> list[str]:
    """:func:`check_names`, and every named tracker importable (checked before any work starts)."""
    names = check_names(report_to)
    missing = [n for n in names if not _installed(n)]
    if missing:
        raise TrackerError(
            f"train.report_to names {', '.join(missing)}, which is not installed "
            f"({'; '.join(INSTALL_HINT[n] for n in missing)})"
        )
    return names


def offline_defaults(report_to: list[str], run_dir: Path) -> dict[str, str]:
    """The environment defaults of :func:`tracker_env` (only what the user has not set)."""
    run_dir = Path(run_dir).resolve()
    want = {}
    if "tensorboard" in report_to:
        want["TENSORBOARD_LOGGING_DIR"] = str(run_dir / "logs")
    if "wandb" in report_to:
        want.update(WANDB_MODE="offline", WANDB_DIR=str(run_dir / "logs"), WANDB_PROJECT=PROJECT)
    if "mlflow" in report_to:
        want.update(MLFLOW_TRACKING_URI=(run_dir / "mlruns").as_uri(), MLFLOW_EXPERIMENT_NAME=PROJECT)
    # the TensorBoard folder is this run's own: always set; the rest only when the user has not
    return {k: v for k, v in want.items() if k == "TENSORBOARD_LOGGING_DIR" or k not in os.environ}


@contextlib.contextmanager
def tracker_env(report_to: list[str], run_dir: Path) -> Iterator[None]:
    """Sets :func:`offline_defaults` for the block (the Trainer's callbacks read them when built)."""
    changes = offline_defaults(report_to, run_dir)
    previous = {k: os.environ.get(k) for k in changes}
    if "WANDB_DIR" in changes:
        Path(changes["WANDB_DIR"]).mkdir(parents=True, exist_ok=True)
    os.environ.update(changes)
    try:
        yield
    finally:
        for k, v in previous.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def flatten_numbers(tree, prefix: str = "", max_depth: int = 6) -> dict[str, float]:
    """Finite numbers of a nested dict as ``{"a/b/c": value}`` (booleans, strings, lists skipped)."""
    out: dict[str, float] = {}
    if max_depth < 0 or not isinstance(tree, dict):
        return out
    for k, v in tree.items():
        key = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(flatten_numbers(v, key, max_depth - 1))
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out[key] = float(v)
    return out


def log_summary(report_to: list[str], run_dir: str | Path, name: str, metrics: dict, step: int = 0) -> list[str]:
    """Logs the numbers of ``metrics`` (nested dicts flattened to ``a/b/c``) as one summary record
    named ``name`` (the W&B / MLflow run name) to every tracker; returns the trackers written.
    TensorBoard writes to ``run_dir/logs/summary/``."""
    names = check_installed(report_to)
    flat = flatten_numbers(metrics)
    if not names or not flat:
        return []
    run_dir = Path(run_dir)
    with tracker_env(names, run_dir):
        for tracker in names:
            {"tensorboard": _tensorboard, "wandb": _wandb, "mlflow": _mlflow}[tracker](run_dir, name, flat, step)
    return names


def _tensorboard(run_dir: Path, name: str, flat: dict, step: int) -> None:
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(run_dir / "logs" / "summary"))
    try:
        for k, v in flat.items():
            writer.add_scalar(k, v, global_step=step)
    finally:
        writer.close()


def _wandb(run_dir: Path, name: str, flat: dict, step: int) -> None:
    import wandb

    run = wandb.init(
        project=os.environ.get("WANDB_PROJECT", PROJECT),
        name=name,
        dir=os.environ["WANDB_DIR"],
        mode=os.environ.get("WANDB_MODE", "offline"),
        job_type="summary",
    )
    try:
        run.log(flat, step=step)
        run.summary.update(flat)
    finally:
        run.finish()


def _mlflow(run_dir: Path, name: str, flat: dict, step: int) -> None:
    import mlflow

    mlflow.set_tracking_uri(os.environ["MLFLOW_TRACKING_URI"])
    mlflow.set_experiment(os.environ.get("MLFLOW_EXPERIMENT_NAME", PROJECT))
    with mlflow.start_run(run_name=name):
        mlflow.log_metrics(flat, step=step)


__all__ = [
    "TRACKERS",
    "TrackerError",
    "check_names",
    "check_installed",
    "offline_defaults",
    "tracker_env",
    "flatten_numbers",
    "log_summary",
]
