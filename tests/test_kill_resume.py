"""Both trainers killed with SIGKILL through the real CLI, then re-run: the weights are bit-identical
to an uninterrupted run and the per-step losses equal; a checkpoint cut while being saved is
discarded and rewritten. (``aqf reproduce`` stages: tests/test_reproduce.py; data generation:
tests/test_dataset.py.)"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from aqf.config import load_config
from aqf.data.generate import generate_split
from small import SMALL_DATA, SMALL_MODEL, VL_FROM_SCRATCH

STEPS = 9
TRAINERS = {
    "backbone": [
        "train",
        "backbone",
        "--steps",
        str(STEPS),
        "--set",
        "train.backbone.eval_rows=2",
        "--set",
        "train.backbone.save_steps=3",
        "--set",
        "train.backbone.logging_steps=1",
        "--set",
        "backbone.max_pixels=3136",
        *sum((["--set", s] for s in SMALL_DATA + VL_FROM_SCRATCH), []),
    ],
    "policy": ["train", "policy", "--steps", str(STEPS), *sum((["--set", s] for s in SMALL_MODEL), [])],
}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("kill") / "train"
    generate_split("train", 3, out, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    return out


def _cmd(trainer: str, data: Path, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "aqf",
        *TRAINERS[trainer][:2],
        "--data",
        str(data),
        "--out",
        str(out),
        *TRAINERS[trainer][2:],
    ]


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1] / "src") + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _run(cmd: list[str]) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]


FINAL = {"backbone": "backbone", "policy": "policy"}  # the folder a finished run saves


def _weights(run: Path, trainer: str) -> dict[str, torch.Tensor]:
    """Every tensor the finished run saved, keyed by file and tensor name."""
    final = run / FINAL[trainer]
    out = {}
    for f in sorted(final.rglob("*.safetensors")):
        for k, v in load_file(f).items():
            out[f"{f.relative_to(final)}:{k}"] = v
    assert out, f"no weights under {final}"
    return out


def _step_losses(run: Path) -> dict[int, float]:
    state = json.loads((run / "checkpoints" / f"checkpoint-{STEPS}" / "trainer_state.json").read_text())
    return {h["step"]: h["loss"] for h in state["log_history"] if "loss" in h}


def _same_run(a: Path, b: Path, trainer: str) -> None:
    wa, wb = _weights(a, trainer), _weights(b, trainer)
    assert wa.keys() == wb.keys()
    differ = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not differ, f"{len(differ)} tensors differ, e.g. {differ[:3]}"
    la, lb = _step_losses(a), _step_losses(b)
    assert sorted(la) == list(range(1, STEPS + 1)) and la == lb
    ma, mb = (json.loads((r / "metrics.json").read_text()) for r in (a, b))
    assert ma["train_loss"] == mb["train_loss"]  # the whole run, not the resumed part


@pytest.fixture(scope="module")
def uninterrupted(data_dir, tmp_path_factory):
    runs = {}
    for trainer in TRAINERS:
        out = tmp_path_factory.mktemp(f"full-{trainer}") / "run"
        _run(_cmd(trainer, data_dir, out))
        runs[trainer] = out
    return runs


@pytest.mark.parametrize("trainer", list(TRAINERS))
def test_sigkill_then_rerun_is_bit_identical(trainer, data_dir, uninterrupted, tmp_path):
    out = tmp_path / "run"
    cmd = _cmd(trainer, data_dir, out)
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(), start_new_session=True
    )
    saved = out / "checkpoints" / "checkpoint-3" / "trainer_state.json"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not saved.exists():
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)  # somewhere in steps 4-9, no clean-up runs
    proc.wait(30)
    assert not (out / "metrics.json").exists()
    _run(cmd)
    m = json.loads((out / "metrics.json").read_text())
    assert m["resumed_from"] and Path(m["resumed_from"]).name in ("checkpoint-3", "checkpoint-6")
    _same_run(uninterrupted[trainer], out, trainer)


@pytest.mark.parametrize("trainer", list(TRAINERS))
def test_checkpoint_cut_while_saving_is_discarded(trainer, data_dir, uninterrupted, tmp_path):
    """A kill while the last checkpoint is written leaves it without trainer_state.json (the Trainer
    writes that last): the re-run resumes from checkpoint-6, rewrites checkpoint-9 and ends
    bit-identical."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(uninterrupted[trainer], out)
    shutil.rmtree(out / FINAL[trainer])
    (out / "metrics.json").unlink()
    (out / "checkpoints" / f"checkpoint-{STEPS}" / "trainer_state.json").unlink()
    _run(_cmd(trainer, data_dir, out))
    m = json.loads((out / "metrics.json").read_text())
    assert Path(m["resumed_from"]).name == "checkpoint-6"
    _same_run(uninterrupted[trainer], out, trainer)


@pytest.mark.parametrize("trainer", list(TRAINERS))
def test_rerun_of_a_finished_run_changes_nothing(trainer, data_dir, uninterrupted, tmp_path):
    """The Trainer resumed at its last step takes one more optimizer step; a finished run started
    again (a study killed between a stage's end and its record) restores it instead."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(uninterrupted[trainer], out)
    _run(_cmd(trainer, data_dir, out))
    assert sorted(p.name for p in (out / "checkpoints").iterdir())[-1] == f"checkpoint-{STEPS}"
    _same_run(uninterrupted[trainer], out, trainer)


def test_a_finished_run_with_sparse_logging_keeps_its_train_loss(data_dir, tmp_path):
    """logging_steps beyond the run's length logged no loss, so a finished run restored at its end had
    nothing to report (train_loss NaN against the uninterrupted value); found by the study kill test."""
    import math

    from aqf.train.pretrain_backbone import pretrain_backbone

    sets = [
        *SMALL_DATA,
        *VL_FROM_SCRATCH,
        "train.backbone.eval_rows=2",
        "train.backbone.logging_steps=50",
        "backbone.max_pixels=3136",
    ]
    first = pretrain_backbone(data_dir, tmp_path / "bb", load_config("tiny", sets), steps=3)
    again = pretrain_backbone(data_dir, tmp_path / "bb", load_config("tiny", sets), steps=3)
    assert math.isfinite(first["train_loss"]) and again["train_loss"] == first["train_loss"]
