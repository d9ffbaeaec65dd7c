"""Trackers (``train.report_to``): names checked at config load, missing packages refused before any
work, offline defaults that respect the user's environment, summaries logged to each tracker."""

from __future__ import annotations

import sys
import types

import pytest

from aqf.config import load_config
from aqf.errors import ConfigError
from aqf.tracking import check_installed, check_names, flatten_numbers, log_summary, offline_defaults, tracker_env

METRICS = {
    "closed_loop": {"given": {"door": {"success": 0.25, "n": 8, "ok": True, "name": "x"}}},
    "probes": {"overall": {"correctness": 0.5, "bad": float("nan")}},
}


def test_names_are_checked_when_the_config_loads():
    assert load_config("tiny").train.report_to == ["tensorboard"]
    assert load_config("tiny", ["train.report_to=[none]"]).train.report_to == ["none"]
    with pytest.raises(ConfigError, match="unknown tracker.*comet"):
        load_config("tiny", ["train.report_to=[tensorboard, comet]"])
    with pytest.raises(ConfigError, match="twice"):
        check_names(["wandb", "wandb"])
    assert check_names(["none"]) == [] and check_names([]) == []


@pytest.mark.skipif(
    "wandb" in sys.modules or __import__("importlib").util.find_spec("wandb") is not None,
    reason="wandb is installed here",
)
def test_a_tracker_that_is_not_installed_is_refused_before_training(tmp_path, capsys):
    from aqf.cli import main

    with pytest.raises(ConfigError, match="pip install wandb"):
        check_installed(["tensorboard", "wandb"])
    out = tmp_path / "run"
    rc = main(
        ["train", "policy", "--data", str(tmp_path / "no-data"), "--out", str(out), "--set", "train.report_to=[wandb]"]
    )
    assert rc != 0 and "wandb, which is not installed" in capsys.readouterr().err
    assert not out.exists()


def test_flatten_keeps_finite_numbers_only():
    assert flatten_numbers(METRICS) == {
        "closed_loop/given/door/success": 0.25,
        "closed_loop/given/door/n": 8.0,
        "probes/overall/correctness": 0.5,
    }


def test_offline_defaults_respect_what_the_user_set(tmp_path, monkeypatch):
    for k in ("WANDB_MODE", "WANDB_DIR", "WANDB_PROJECT", "MLFLOW_TRACKING_URI", "MLFLOW_EXPERIMENT_NAME"):
        monkeypatch.delenv(k, raising=False)
    d = offline_defaults(["tensorboard", "wandb", "mlflow"], tmp_path)
    assert d["WANDB_MODE"] == "offline" and d["MLFLOW_TRACKING_URI"] == (tmp_path / "mlruns").resolve().as_uri()
    assert d["TENSORBOARD_LOGGING_DIR"] == str((tmp_path / "logs").resolve())
    monkeypatch.setenv("WANDB_MODE", "online")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://mlflow.example:5000")
    d = offline_defaults(["wandb", "mlflow"], tmp_path)
    assert "WANDB_MODE" not in d and "MLFLOW_TRACKING_URI" not in d
    with tracker_env(["wandb"], tmp_path):
        import os

        assert os.environ["WANDB_MODE"] == "online" and os.environ["WANDB_PROJECT"] == "action-qformer"
    assert "WANDB_PROJECT" not in __import__("os").environ  # restored afterwards


def test_summary_goes_to_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    assert log_summary(["tensorboard"], tmp_path, "eval:x", METRICS, step=7) == ["tensorboard"]
    ev = EventAccumulator(str(tmp_path / "logs" / "summary"))
    ev.Reload()
    (s,) = ev.Scalars("closed_loop/given/door/success")
    assert s.step == 7 and s.value == pytest.approx(0.25)
    assert log_summary([], tmp_path, "x", METRICS) == [] and log_summary(["none"], tmp_path, "x", METRICS) == []


class _Recorder:
    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        return lambda *a, **k: self.calls.append((name, a, k))


def test_summary_goes_to_wandb_and_mlflow_offline_by_default(tmp_path, monkeypatch):
    """The adapters' calls, against stand-in modules (neither package is a dependency here)."""
    for k in ("WANDB_MODE", "WANDB_DIR", "MLFLOW_TRACKING_URI"):
        monkeypatch.delenv(k, raising=False)
    wandb_run = types.SimpleNamespace(logged=[], summary={}, finished=False)
    wandb_run.log = lambda d, step: wandb_run.logged.append((d, step))
    wandb_run.finish = lambda: setattr(wandb_run, "finished", True)
    inits = []
    fake_wandb = types.ModuleType("wandb")
    fake_wandb.init = lambda **kw: inits.append(kw) or wandb_run
    rec = _Recorder()

    class _Run:
        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

    fake_mlflow = types.ModuleType("mlflow")
    fake_mlflow.set_tracking_uri = rec.set_tracking_uri
    fake_mlflow.set_experiment = rec.set_experiment
    fake_mlflow.log_metrics = rec.log_metrics
    fake_mlflow.start_run = lambda **kw: rec.calls.append(("start_run", (), kw)) or _Run()
    monkeypatch.setitem(sys.modules, "wandb", fake_wandb)
    monkeypatch.setitem(sys.modules, "mlflow", fake_mlflow)

    assert log_summary(["wandb", "mlflow"], tmp_path, "eval:run1", METRICS, step=3) == ["wandb", "mlflow"]
    assert inits[0]["mode"] == "offline" and inits[0]["name"] == "eval:run1"
    assert inits[0]["dir"] == str((tmp_path / "logs").resolve())
    assert wandb_run.logged == [(flatten_numbers(METRICS), 3)] and wandb_run.finished
    assert wandb_run.summary["probes/overall/correctness"] == 0.5
    names = [c[0] for c in rec.calls]
    assert names == ["set_tracking_uri", "set_experiment", "start_run", "log_metrics"]
    assert rec.calls[0][1][0] == (tmp_path / "mlruns").resolve().as_uri()
    assert rec.calls[3][1][0] == flatten_numbers(METRICS) and rec.calls[3][2]["step"] == 3

    monkeypatch.setenv("WANDB_MODE", "online")
    log_summary(["wandb"], tmp_path, "eval:run2", METRICS)
    assert inits[1]["mode"] == "online"
