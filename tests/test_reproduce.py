"""End to end: a tiny ``aqf reproduce`` study, killed in the middle of a stage and resumed, produces
a report with every section; a different config in the same folder is refused."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aqf.cli import main
from aqf.reproduce.report import SECTIONS
from small import SMALL_MODEL

SMOKE = SMALL_MODEL + [
    "data.dataset.workers=1", "reproduce.train_episodes=3", "reproduce.val_episodes=1", "reproduce.shifted_episodes=4",
    "reproduce.backbone_steps=3", "reproduce.policy_steps=4", "reproduce.closed_loop_episodes=1",
    "reproduce.max_control_steps=2", "reproduce.probe_views=1", "reproduce.probe_scene_seeds=[0]",
    "reproduce.report_figures=1", "train.backbone.eval_rows=8", "train.backbone.batch_size=2",
    "eval.closed_loop.max_new_tokens=5", "eval.closed_loop.num_samples=3", "eval.probes.num_samples=3",
    "analysis.max_per_class=8", "analysis.attention_rows=4", "analysis.num_samples=3"]
KILL_AFTER = "train/seed0/direct_fusion-full_update"


def _args(out: Path) -> list[str]:
    return ["reproduce", "--preset", "tiny", "--out", str(out)] + sum((["--set", s] for s in SMOKE), [])


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1] / "src") + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _state(out: Path) -> dict:
    try:
        return json.loads((out / "stages.json").read_text())["stages"]
    except (OSError, json.JSONDecodeError, KeyError):
        return {}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Runs the study once, killing it (SIGKILL) right after KILL_AFTER completes, i.e. inside the
    next stage, then resumes it to the end. Returns (folder, state at the kill, resumed stdout)."""
    out = tmp_path_factory.mktemp("repro") / "study"
    cmd = [sys.executable, "-m", "aqf"] + _args(out)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=_env(), start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None and KILL_AFTER not in _state(out):
        time.sleep(0.05)
    assert proc.poll() is None, proc.stdout.read().decode()[-3000:]
    time.sleep(1.0)                                      # inside the next stage (a model is being built/trained)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)
    at_kill = _state(out)
    resumed = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=900)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    return out, at_kill, resumed.stdout


def test_killed_run_resumes_where_it_stopped(study):
    out, at_kill, stdout = study
    assert KILL_AFTER in at_kill and "report" not in at_kill
    m = re.search(r"resuming: (\d+) of (\d+) stages are complete and skipped", stdout)
    assert m and int(m.group(1)) == len(at_kill) and int(m.group(2)) > len(at_kill)
    final = _state(out)
    assert "report" in final and all(v["complete"] for v in final.values())
    for key, rec in at_kill.items():                     # stages done before the kill were not run again
        assert final[key]["finished"] == rec["finished"]
    assert (out / "seed0" / "train" / "action_qformer-full_update" / "policy").is_dir()


def test_report_has_every_section_and_is_self_contained(study):
    out, _, _ = study
    md = (out / "report.md").read_text()
    for i, title in enumerate(SECTIONS, 1):
        assert f"## {i}. {title}" in md
    for needle in ("Paper DF", "Plain statement", "Wall time per stage", "Task Success", "Correctness",
                   "Left-right distinction", "Rewriting subspace", "preset `tiny`", "Hardware",
                   "Instruction competence", "Majority direction", "Baseline: oracle", "Baseline: always turn left",
                   "Baseline: visible-goal rule"):
        assert needle in md, needle
    figs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(figs) >= 8 and all((out / f).is_file() for f in figs)
    kinds = " ".join(figs)
    for k in ("frames_", "overlay_", "probe_", "distinction_bars", "drift_scatter", "attention_overlay", "compare_bars"):
        assert k in kinds, k
    html = (out / "report.html").read_text()
    srcs = re.findall(r'<img[^>]*src="([^"]+)"', html)
    assert len(srcs) == len(figs) and all(s.startswith("data:image/") for s in srcs)
    # the study's headline numbers went to the default tracker (TensorBoard) too
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    ev = EventAccumulator(str(out / "logs" / "summary"))
    ev.Reload()
    assert any(t.startswith("action_qformer/success_given") for t in ev.Tags()["scalars"]), ev.Tags()["scalars"]
    assert "<table>" in html and "missing figure" not in html


def test_rerun_skips_everything_and_a_different_config_is_refused(study, capsys):
    out, _, _ = study
    before = (out / "report.md").read_text()
    assert main(_args(out)) == 0
    assert "all " in capsys.readouterr().out and (out / "report.md").read_text() == before
    assert main(_args(out) + ["--set", "reproduce.policy_steps=5"]) == 2
    err = capsys.readouterr().err
    assert "different config" in err and "reproduce.policy_steps: 4 -> 5" in err and "--force" in err


@pytest.mark.slow
def test_full_study_over_two_seeds_reports_ablations_and_seed_intervals(tmp_path, capsys):
    out = tmp_path / "full"
    assert main(_args(out) + ["--full", "--seeds", "2"]) == 0
    state = _state(out)
    assert len(state) == 57 and all(v["complete"] for v in state.values())
    md = (out / "report.md").read_text()
    assert "**Across 2 seeds**" in md and "(seeds)" in md
    for name in ("image latent", "query-only", "Action QFormer (2 layers"):       # the ablations are evaluated
        assert name in md, name
    assert "lang. backbone blocked" in md.lower() or "lang_backbone_blocked" in md
    figs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert "report/figures/seed_success_generated.png" in figs and all((out / f).is_file() for f in figs)
