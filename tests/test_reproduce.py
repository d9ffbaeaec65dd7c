"""End to end: a tiny ``aqf reproduce`` study, killed (SIGKILL) inside every stage type and resumed,
equals an uninterrupted one and produces a report with every section; a different config in the
same folder is refused."""

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from aqf.cli import main
from aqf.reproduce.lanes import LOG_DIR, stage_log_name
from aqf.reproduce.report import SECTIONS
from small import SMALL_MODEL

SMOKE = SMALL_MODEL + [
    "data.dataset.workers=1",
    "reproduce.train_episodes=3",
    "reproduce.val_episodes=1",
    "reproduce.shifted_episodes=4",
    "reproduce.backbone_steps=3",
    "reproduce.vision_steps=4",
    "train.vision.scenes=2",
    "train.vision.views_per_scene=4",
    "train.vision.eval_scenes=1",
    "train.vision.batch_size=4",
    "reproduce.policy_steps=4",
    "reproduce.closed_loop_episodes=1",
    "reproduce.max_control_steps=2",
    "reproduce.probe_views=1",
    "reproduce.probe_scene_seeds=[0]",
    "reproduce.report_figures=1",
    "train.backbone.eval_rows=8",
    "train.backbone.batch_size=2",
    "eval.closed_loop.max_new_tokens=5",
    "eval.closed_loop.num_samples=3",
    "eval.probes.num_samples=3",
    "analysis.max_per_class=8",
    "analysis.attention_rows=4",
    "analysis.num_samples=3",
    # one pressure cell per interface beside its reference, 2 steps each (at the base rate: a 10x
    # rate amplifies the thread-order rounding that --jobs 2 is allowed beyond the 1e-4 compared)
    "reproduce.sweep.r_end=[0.0]",
    "reproduce.sweep.backbone_lr_scale=[1.0]",
    "reproduce.sweep.steps=2",
    "reproduce.sweep.eval_rows=16",
]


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


def _cmd(out: Path, kill_in: str | None = None, delay: float = 0.0) -> list[str]:
    if kill_in is None:
        return [sys.executable, "-m", "aqf"] + _args(out)
    return [sys.executable, str(Path(__file__).with_name("kill_in_stage.py")), kill_in, f"{delay:.2f}"] + _args(out)


def _aqf(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=900)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The same study, uninterrupted."""
    out = tmp_path_factory.mktemp("repro-ref") / "study"
    done = _aqf(_cmd(out))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out


def _kill_targets(out: Path) -> list[str]:
    """The first stage of each stage type (data, baselines, backbone, train, open_loop, probes,
    closed_loop, compare, analysis, report), in plan order."""
    from aqf.reproduce.pipeline import Study, plan

    keys = [st.key for st in plan(Study.create("tiny", out, SMOKE))]
    firsts: dict[str, str] = {}
    for k in keys:
        firsts.setdefault(k.split("/")[0], k)
    return list(firsts.values())


@pytest.fixture(scope="module")
def study(reference, tmp_path_factory):
    """The study killed with SIGKILL inside the first stage of every stage type in turn (half-way
    through it, by the uninterrupted run's stage times) and re-run each time; the last re-run
    finishes it. Returns (folder, {target: state at its kill}, the stdouts of the re-runs)."""
    out = tmp_path_factory.mktemp("repro") / "study"
    seconds = {k: v["seconds"] for k, v in _state(reference).items()}
    at_kill, stdouts = {}, []
    for target in _kill_targets(out):
        killed = _aqf(_cmd(out, target, max(0.05, seconds[target] / 2)))
        assert killed.returncode == -signal.SIGKILL, killed.stdout[-3000:] + killed.stderr[-3000:]
        at_kill[target] = _state(out)
        stdouts.append(killed.stdout)
    resumed = _aqf(_cmd(out))
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    return out, at_kill, stdouts + [resumed.stdout]


def test_killed_run_resumes_where_it_stopped(study):
    out, at_kill, stdouts = study
    assert [t.split("/")[0] for t in at_kill] == [
        "vision",
        "data",
        "baselines",
        "backbone",
        "train",
        "open_loop",
        "probes",
        "closed_loop",
        "compare",
        "analysis",
        "sweep",
        "report",
    ]
    final = _state(out)
    assert all(v["complete"] for v in final.values())
    states = list(at_kill.values())
    for i, (target, state) in enumerate(at_kill.items()):
        assert target not in state  # killed inside it, before it was recorded
        if i and states[i - 1]:  # the re-run skipped what was complete
            m = re.search(r"resuming: (\d+) of (\d+) stages are complete and skipped", stdouts[i])
            assert m and int(m.group(1)) == len(states[i - 1]), stdouts[i][-2000:]
        for key, rec in state.items():  # stages done before a kill were not run again
            assert final[key]["finished"] == rec["finished"]
    assert (out / "seed0" / "train" / "action_qformer-full_update" / "policy").is_dir()


def test_killed_run_equals_the_uninterrupted_one(study, reference):
    """Weights bit-identical, per-step losses equal, every result file equal up to timings and paths."""
    import torch
    from safetensors.torch import load_file

    out, _, _ = study
    weights = sorted(
        str(p.relative_to(reference)) for p in reference.rglob("*.safetensors") if "checkpoints" not in p.parts
    )
    assert weights == sorted(
        str(p.relative_to(out)) for p in out.rglob("*.safetensors") if "checkpoints" not in p.parts
    )
    assert any(w.startswith("backbone/") for w in weights) and sum("/policy/" in w for w in weights) >= 4
    for rel in weights:
        a, b = load_file(reference / rel), load_file(out / rel)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), rel
    for run in (reference / "seed0" / "train").iterdir():
        assert _step_losses(run) == _step_losses(out / "seed0" / "train" / run.name), run.name
    ref, got = _result_files(reference), _result_files(out)
    assert ref.keys() == got.keys() and len(ref) > 50
    assert [k for k in ref if ref[k] != got[k]] == []


def test_a_study_with_jobs_2_completes_like_the_sequential_one(reference, tmp_path):
    """--jobs 2: every stage in its own process, two at a time; the same stages, result files and
    (to rounding: threads change the order of sums) the same weights as the run without it."""
    import torch
    from safetensors.torch import load_file

    out = tmp_path / "study"
    done = _aqf(_cmd(out) + ["--jobs", "2"])
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "stages complete" in done.stdout and "up to 2 at once" in done.stdout
    state, ref_state = _state(out), _state(reference)
    assert state.keys() == ref_state.keys() and all(v["complete"] for v in state.values())
    for key in state:  # each stage ran in its own process, with its log
        assert (out / LOG_DIR / f"{stage_log_name(key)}.log").is_file(), key
    weights = sorted(
        str(p.relative_to(reference)) for p in reference.rglob("*.safetensors") if "checkpoints" not in p.parts
    )
    assert weights == sorted(
        str(p.relative_to(out)) for p in out.rglob("*.safetensors") if "checkpoints" not in p.parts
    )
    for rel in weights:
        a, b = load_file(reference / rel), load_file(out / rel)
        assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-4) for k in a), rel
    assert _result_files(out).keys() == _result_files(reference).keys()
    report = (out / "report.md").read_text()
    assert (out / "report.html").is_file() and "(up to 2 stages ran at once, `--jobs 2`)" in report
    runs = json.loads((out / "stages.json").read_text())["runs"]
    assert (
        len(runs) == 1 and runs[0]["jobs"] == 2 and 0 < runs[0]["seconds"] < sum(v["seconds"] for v in state.values())
    )


def _step_losses(run: Path) -> dict[int, float]:
    last = max(run.glob("checkpoints/checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
    state = json.loads((last / "trainer_state.json").read_text())
    return {h["step"]: h["loss"] for h in state["log_history"] if "loss" in h}


# what may differ between two runs of the same study: wall times, the command line, the code's state,
# and the frozen tower's frame-cache counters (a backbone resumed from its last checkpoint trains
# no step in the resuming process, so its cache sees no frame: a kill inside the 3-step backbone
# stage lands there by chance)
_RUN_SPECIFIC = {
    "frozen_tower_features",
    "timings_ms",
    "timing",
    "train_seconds",
    "render_seconds",
    "wall_seconds",
    "seconds",
    "command",
    "code_version",
    "resumed_from",
    "train_runtime",
    "train_samples_per_second",
    "train_steps_per_second",
}


def _normal(obj, root: Path):
    if isinstance(obj, dict):
        return {k: _normal(v, root) for k, v in obj.items() if k not in _RUN_SPECIFIC}
    if isinstance(obj, list):
        return [_normal(v, root) for v in obj]
    if isinstance(obj, float) and obj != obj:
        return "nan"
    if isinstance(obj, str):
        return obj.replace(str(root), "<root>")
    return obj


def _result_files(root: Path) -> dict[str, object]:
    """Every JSON / JSON-lines result of a study (not its data, checkpoints, state or timings)."""
    out = {}
    for f in sorted(root.rglob("*.json")) + sorted(root.rglob("*.jsonl")):
        rel = f.relative_to(root)
        if (
            rel.parts[0] in ("data", "stages.json", "study.json")
            or "checkpoints" in rel.parts
            or f.name == "timings.json"
        ):
            continue
        text = f.read_text()
        value = (
            [json.loads(line) for line in text.splitlines() if line.strip()]
            if f.suffix == ".jsonl"
            else json.loads(text)
        )
        out[str(rel)] = _normal(value, root)
    return out


def test_report_has_every_section_and_is_self_contained(study):
    out, _, _ = study
    md = (out / "report.md").read_text()
    for i, title in enumerate(SECTIONS, 1):
        assert f"## {i}. {title}" in md
    for needle in (
        "Paper DF",
        "Plain statement",
        "Wall time per stage",
        "Task Success",
        "Correctness",
        "Left-right distinction",
        "Rewriting subspace",
        "preset `tiny`",
        "Hardware",
        "Instruction competence",
        "Majority direction",
        "Baseline: oracle",
        "Baseline: always turn left",
        "Baseline: visible-goal rule",
        "Verdict rule",
        "how the episodes ended",
        "correct and collision-free",
    ):
        assert needle in md, needle
    assert "same direction" not in md
    # the same claims for machines: every claim with its difference's interval, unit and verdict
    claims = json.loads((out / "claims.json").read_text())
    assert len(claims["claims"]) == 8 and claims["seeds"] == 1
    for c in claims["claims"]:
        assert c["status"] in ("reproduced", "opposite", "not separated", "not measured"), c
        assert {"value", "lo", "hi", "interval_method", "unit", "baselines", "ours"} <= set(c)
    units = {c["key"]: c["unit"] for c in claims["claims"]}
    assert units["success_generated"] == "episodes" and units["instruction_direction"] == "episodes"
    assert units["probe_correctness"] == "items" and units["action_repr_cosine"] == "rows"
    names = {b["name"] for c in claims["claims"] for b in c["baselines"]}
    assert {"always turn left", "visible-goal rule", "oracle"} <= names
    # the reference agents ran once, in their own stage and folder, not beside a policy
    assert (out / "baselines" / "closed_loop" / "baselines" / "oracle").is_dir()
    assert not (out / "seed0" / "eval" / "direct_fusion-full_update" / "closed_loop" / "baselines").exists()
    assert "Baseline: oracle" in (out / "seed0" / "eval" / "compare" / "compare.md").read_text()
    figs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(figs) >= 8 and all((out / f).is_file() for f in figs)
    kinds = " ".join(figs)
    for k in (
        "frames_",
        "overlay_",
        "probe_",
        "distinction_bars",
        "drift_scatter",
        "attention_overlay",
        "compare_bars",
    ):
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


def test_every_policy_has_its_given_instruction_numbers_on_the_whole_val_split(study):
    out, _, _ = study
    pol = json.loads((out / "report" / "policies.json").read_text())
    assert {"reference", "df_reference", "df_full", "aqf_full"} <= set(pol) and pol["seed"] == 0
    assert pol["command"].startswith("aqf reproduce --preset tiny --set ")
    for key in ("reference", "df_reference", "df_full", "aqf_full"):
        e = pol[key]
        ol = json.loads((out / "seed0" / "eval" / e["run"] / "open_loop-val.json").read_text())["open_loop"]
        assert e["val"]["source"].startswith("every val row") and e["val"]["rows"] == ol["rows"]
        assert e["val"]["direction_agreement"] == ol["direction_agreement"]
        assert e["val"]["majority_direction_baseline"] == ol["majority_direction_baseline_agreement"]
        assert e["steps"] == 4 and e["seconds"]["train"] > 0 and e["seconds"]["open_loop"] > 0
        assert set(e["probes"]) == {
            "directional_control",
            "object_grounding",
            "motion_templates",
            "object_located",
            "all",
        }
        assert all(0.0 <= v <= 1.0 for v in e["probes"].values())
        blind = e["probe_blind_baselines"]["object_grounding"]
        assert blind["baseline"] in ("straight", "left", "right", "random_object") and 0 < blind["correctness"] < 1
    # the whole val split, not the training run's 64-row cap (a 1-episode split: fewer rows than that)
    m = json.loads((out / "seed0" / "train" / "action_qformer-full_update" / "metrics.json").read_text())
    assert pol["aqf_full"]["val"]["rows"] == m["val_rows"]
    assert "Probe: directional control" in (out / "report.md").read_text()
    assert "(blind " in (out / "report.md").read_text()


def test_rerun_skips_everything_and_a_different_config_is_refused(study, capsys):
    out, _, _ = study
    before = (out / "report.md").read_text()
    assert main(_args(out)) == 0
    assert "all " in capsys.readouterr().out and (out / "report.md").read_text() == before
    assert main(_args(out) + ["--set", "reproduce.policy_steps=5"]) == 2
    err = capsys.readouterr().err
    assert "different config" in err and "reproduce.policy_steps: 4 -> 5" in err and "--force" in err


def test_list_stages_writes_nothing_and_until_stops_after_the_named_stage(tmp_path, capsys):
    out = tmp_path / "until"
    assert main(_args(out) + ["--list-stages", "--until", "backbone"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert listed == ["vision", "data/train", "data/val", "data/shifted", "backbone"] and not out.exists()
    assert main(_args(out) + ["--until", "bakbone"]) == 2
    assert "no stage 'bakbone'" in capsys.readouterr().err and not out.exists()
    assert main(_args(out) + ["--until", "data/val"]) == 0
    assert "stopped after 'data/val'" in capsys.readouterr().out
    assert set(_state(out)) == {"data/val"} and not (out / "report.md").exists()


@pytest.mark.slow
def test_full_study_over_two_seeds_reports_ablations_and_seed_intervals(tmp_path, capsys):
    out = tmp_path / "full"
    assert main(_args(out) + ["--full", "--seeds", "2"]) == 0
    state = _state(out)
    assert len(state) == 57 and all(v["complete"] for v in state.values())
    md = (out / "report.md").read_text()
    assert "**Across 2 seeds**" in md and "(seeds)" in md
    for name in ("image latent", "query-only", "Action QFormer (2 layers"):  # the ablations are evaluated
        assert name in md, name
    assert "lang. backbone blocked" in md.lower() or "lang_backbone_blocked" in md
    figs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert "report/figures/seed_success_generated.png" in figs and all((out / f).is_file() for f in figs)
