"""The pieces of ``aqf reproduce`` without running a study: preset inheritance, the stage runner,
the study folder's identity, the run plan, seed aggregation, the claims and the HTML embedding."""

import json
import math

import pytest
from scipy import stats

from aqf.config import load_config
from aqf.errors import AQFError, ConfigError
from aqf.reproduce import claims as C
from aqf.reproduce.aggregate import pooled_rate, seed_interval, study_numbers
from aqf.reproduce.pipeline import MAIN_ROUTING, Study, plan, run_specs
from aqf.reproduce.report import render_html
from aqf.reproduce.stage_state import stages_until
from aqf.reproduce.stages import STATE_FILE, Stage, open_study, read_state, run_stages


def test_presets_extend_each_other(tmp_path):
    (tmp_path / "base.yaml").write_text("extends: tiny\nseed: 4\nreproduce:\n  seeds: 2\n")
    (tmp_path / "top.yaml").write_text(f"extends: {tmp_path / 'base.yaml'}\nreproduce:\n  policy_steps: 7\n")
    cfg = load_config(str(tmp_path / "top.yaml"))
    tiny = load_config("tiny")
    assert cfg.seed == 4 and cfg.reproduce.seeds == 2 and cfg.reproduce.policy_steps == 7
    assert cfg.reproduce.train_episodes == tiny.reproduce.train_episodes  # merged key by key, not replaced
    assert cfg.policy.action_qformer.d_model == tiny.policy.action_qformer.d_model
    assert cfg.preset == "top"
    (tmp_path / "loop.yaml").write_text(f"extends: {tmp_path / 'loop.yaml'}\n")
    with pytest.raises(ConfigError, match="extends itself"):
        load_config(str(tmp_path / "loop.yaml"))
    (tmp_path / "bad.yaml").write_text("extends: [tiny]\n")
    with pytest.raises(ConfigError, match="'extends' must name a preset"):
        load_config(str(tmp_path / "bad.yaml"))
    with pytest.raises(ConfigError, match="reproduce.seeds must be >= 1"):
        load_config("tiny", ["reproduce.seeds=0"])


def test_study_and_paper_presets_load_at_their_scale():
    study, paper = load_config("study"), load_config("paper")
    assert (
        study.reproduce.seeds == 3 and (study.reproduce.closed_loop_episodes or study.eval.closed_loop.episodes) >= 32
    )
    assert paper.reproduce.backbone_steps == 0 and paper.backbone.source.endswith("Qwen2.5-VL-3B-Instruct")


def test_run_plan_default_and_full():
    default = run_specs(False)
    assert [s.name for s in default[:2]] == ["direct_fusion-full_update", "action_qformer-full_update"]
    assert {s.routing for s in default} == {MAIN_ROUTING, "action_update_blocked"} and len(default) == 4
    assert [s.name for s in default if s.evaluate] == ["direct_fusion-full_update", "action_qformer-full_update"]
    full = run_specs(True)
    assert len(full) == 12 and len({s.name for s in full}) == 12
    abl = [s for s in full if s.ablation]
    assert len(abl) == 4 and all(s.evaluate and not s.analyse for s in abl)
    assert "policy.action_qformer.query_only=true" in next(s for s in abl if s.ablation == "query_only").overrides


def test_stage_keys_cover_every_step_of_the_study(tmp_path):
    study = Study.create("tiny", tmp_path / "s", ["reproduce.seeds=2"])
    keys = [s.key for s in plan(study)]
    assert keys[:6] == ["vision", "data/train", "data/val", "data/shifted", "baselines", "backbone"]
    assert keys[-1] == "report"
    for seed in (0, 1):
        assert f"train/seed{seed}/action_qformer-full_update" in keys and f"analysis/seed{seed}" in keys
        assert f"closed_loop/seed{seed}/direct_fusion-full_update" in keys
        assert f"probes/seed{seed}/action_qformer-full_update" in keys
    assert not any(k.startswith("closed_loop") and "blocked" in k for k in keys)
    # every run gets its open-loop report on the whole val split; the references are probed too
    for run in ("direct_fusion-full_update", "action_qformer-action_update_blocked"):
        assert f"open_loop/seed0/{run}" in keys and f"probes/seed0/{run}" in keys
    assert keys.index("open_loop/seed0/direct_fusion-full_update") > keys.index(
        "train/seed0/action_qformer-action_update_blocked"
    )
    assert next(s for s in plan(study) if s.key == "report").refresh
    assert "backbone" not in [s.key for s in plan(Study.create("tiny", tmp_path / "p", ["reproduce.backbone_steps=0"]))]
    # the backbone stage's phase 1 runs at the study's scale: the tiny demo's 600 vision steps, or none
    assert study.cfg.train.vision.steps == 600 == study.backbone_config().train.vision.steps
    by_key = {s.key: s for s in plan(study)}
    assert "vision tower (600 steps on" in by_key["vision"].title and "VL-pretrain" in by_key["backbone"].title
    # what --jobs may run side by side: the tower's own frames beside the data; a policy after the
    # backbone, its evaluations after it; the tables, analysis and report after everything before
    assert by_key["vision"].needs == () and by_key["data/shifted"].needs == ()
    assert set(by_key["backbone"].needs) == {"vision", "data/train", "data/val", "data/shifted"}
    assert by_key["backbone"].after == ("baselines",)
    # the closed-loop reference agents need no policy: beside phase 1, once the data splits are done
    assert by_key["baselines"].needs == () and "reference agents" in by_key["baselines"].title
    assert "backbone" in by_key["train/seed1/direct_fusion-full_update"].needs
    assert by_key["probes/seed0/action_qformer-full_update"].needs == ("train/seed0/action_qformer-full_update",)
    assert "train/seed0/direct_fusion-full_update" in by_key["open_loop/seed0/direct_fusion-full_update"].needs
    assert by_key["compare/seed0"].needs is None and by_key["report"].needs is None
    # without phase 1 the tiny preset's frozen tower would stay random: refused before any stage
    with pytest.raises(ConfigError, match="randomly initialised"):
        plan(Study.create("tiny", tmp_path / "q", ["reproduce.vision_steps=0"]))
    no_vision = Study.create("tiny", tmp_path / "q", ["reproduce.vision_steps=0", "train.backbone.vision_lr_scale=0.1"])
    assert "vision" not in [s.key for s in plan(no_vision)]
    study_scale = Study.create("study", tmp_path / "r")
    assert study_scale.backbone_config().train.vision.steps == 2000 == study_scale.cfg.train.vision.steps
    pc = study.policy_config(1, run_specs(False)[1])
    assert pc.seed == 1 and pc.policy.interface == "action_qformer" and pc.train.policy.steps == study.policy_steps
    assert pc.backbone.source == str((tmp_path / "s" / "backbone" / "backbone").resolve())


def test_until_keeps_a_stage_and_what_it_needs_in_plan_order(tmp_path):
    stages = plan(Study.create("tiny", tmp_path / "s"))
    keys = [s.key for s in stages_until(stages, "backbone")]  # the baselines: an order, not read
    assert keys == ["vision", "data/train", "data/val", "data/shifted", "backbone"]
    # a probe of the reference needs its own training, and through it the backbone and data, nothing else
    probe = "probes/seed0/action_qformer-action_update_blocked"
    keys = [s.key for s in stages_until(stages, probe)]
    assert keys[-2:] == ["train/seed0/action_qformer-action_update_blocked", probe] and "backbone" in keys
    assert not any(k.startswith(("train/seed0/direct", "open_loop", "closed_loop")) for k in keys)
    # a stage with needs=None (the report) needs every stage before it
    assert [s.key for s in stages_until(stages, "report")] == [s.key for s in stages]
    with pytest.raises(AQFError, match="no stage 'bakbone'.*backbone"):
        stages_until(stages, "bakbone")


def test_until_runs_only_those_stages_and_a_later_run_resumes_the_rest(tmp_path):
    ran = []
    stages = [
        Stage("a", "A", lambda: ran.append("a"), needs=()),
        Stage("b", "B", lambda: ran.append("b"), needs=()),
        Stage("c", "C", lambda: ran.append("c"), needs=("a",)),
        Stage("d", "D", lambda: ran.append("d")),
    ]
    run_stages(tmp_path, stages_until(stages, "c"), echo=lambda s: None)
    assert ran == ["a", "c"] and set(read_state(tmp_path)["stages"]) == {"a", "c"}
    run_stages(tmp_path, stages, echo=lambda s: None)
    assert ran == ["a", "c", "b", "d"]


def test_stage_runner_skips_complete_stages_and_never_marks_a_failed_one(tmp_path):
    ran = []

    def ok(name):
        return lambda: ran.append(name) or {"name": name}

    def boom():
        raise RuntimeError("killed mid-stage")

    stages = [Stage("a", "A", ok("a")), Stage("b", "B", boom), Stage("c", "C", ok("c"))]
    with pytest.raises(RuntimeError):
        run_stages(tmp_path, stages, echo=lambda s: None)
    st = read_state(tmp_path)
    assert ran == ["a"] and list(st["stages"]) == ["a"] and st["stages"]["a"]["summary"] == {"name": "a"}
    lines = []
    stages[1] = Stage("b", "B", ok("b"))
    run_stages(tmp_path, stages, echo=lines.append)
    assert ran == ["a", "b", "c"] and "1 of 3 stages are complete" in lines[0]
    runs = read_state(tmp_path)["runs"]  # each run's wall time, the killed one's up to its last stage
    assert [r["jobs"] for r in runs] == [1, 1] and all(r["seconds"] >= 0 and r["started"] for r in runs)
    assert set(json.loads((tmp_path / STATE_FILE).read_text())["stages"]) == {"a", "b", "c"}


def test_a_resumed_run_removes_the_temporaries_a_killed_one_left_and_keeps_every_result(tmp_path):
    """A SIGKILL runs no cleanup: the half-written files of atomic_path / atomic_dir stay behind (the
    fresh-clone CI once found `.steps.<random>.jsonl` after a killed study) until the next run."""
    import os
    import signal
    import subprocess
    import sys

    from aqf.io import atomic_path, atomic_write_text, remove_stale_temporaries

    block = tmp_path / "baselines" / "given"
    atomic_write_text(block / "steps.jsonl", "{}\n")
    killed = subprocess.run(  # a process killed inside an atomic write, as a killed stage is
        [
            sys.executable,
            "-c",
            "import os, signal, sys; from pathlib import Path; from aqf.io import atomic_path, atomic_dir\n"
            "with atomic_dir(Path(sys.argv[1]) / 'shard-1') as d:\n"
            "    with atomic_path(Path(sys.argv[1]) / 'steps.jsonl') as t:\n"
            "        t.write_text('half'); os.kill(os.getpid(), signal.SIGKILL)",
            str(block),
        ]
    )
    assert killed.returncode == -signal.SIGKILL
    left = sorted(p.name for p in block.iterdir())
    assert len(left) == 3 and "steps.jsonl" in left and all(n.startswith(".") for n in left if n != "steps.jsonl")
    with atomic_path(block / "kept.json") as t:  # a finished atomic write: its result is kept
        t.write_text("{}")
    (block / ".hidden.config").write_text("a user's dotfile")
    lines = []
    run_stages(tmp_path, [Stage("a", "A", lambda: {})], echo=lines.append)
    assert "removed 2 half-written temporary file(s)" in lines[0]
    assert sorted(os.listdir(block)) == [".hidden.config", "kept.json", "steps.jsonl"]
    assert (block / "steps.jsonl").read_text() == "{}\n" and remove_stale_temporaries(tmp_path) == []


def test_a_refresh_stage_reruns_only_when_a_stage_before_it_ran(tmp_path):
    ran = []

    def ok(name):
        return lambda: ran.append(name) or {}

    stages = [Stage("a", "A", ok("a")), Stage("report", "R", ok("report"), refresh=True)]
    run_stages(tmp_path, stages, echo=lambda s: None)
    run_stages(tmp_path, stages, echo=lambda s: None)  # nothing new: the report is not rewritten
    assert ran == ["a", "report"]
    # a study that gained a stage (a newer release's plan) rewrites its report after it
    run_stages(tmp_path, [stages[0], Stage("b", "B", ok("b")), stages[1]], echo=lambda s: None)
    assert ran == ["a", "report", "b", "report"]


def test_a_study_folder_refuses_another_config_unless_forced(tmp_path):
    root = tmp_path / "run"
    open_study(root, {"config": {"seed": 0, "x": 1}})
    (root / "result.txt").write_text("keep me")
    open_study(root, {"config": {"seed": 0, "x": 1}})  # same study: reopened
    with pytest.raises(AQFError, match=r"different config \(config.x: 1 -> 2\).*--force"):
        open_study(root, {"config": {"seed": 0, "x": 2}})
    open_study(root, {"config": {"seed": 0, "x": 2}}, force=True)
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
    assert len(aside) == 1 and (aside[0] / "result.txt").read_text() == "keep me"  # nothing lost
    assert json.loads((root / "study.json").read_text())["config"]["x"] == 2 and not (root / "result.txt").exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    with pytest.raises(AQFError, match="is not a study folder"):
        open_study(other, {"config": {}})


def test_a_study_recorded_before_a_new_config_field_reopens(tmp_path):
    """A study folder written before a field existed reopens while that field keeps its default
    (its stages ran that way), and with a speed-only setting changed; a setting that changes
    results is refused."""
    from aqf.config import load_config, to_dict

    config = to_dict(load_config("tiny"))
    recorded = json.loads(json.dumps(config))
    del recorded["backbone"]["vision_runner"]
    root = tmp_path / "study"
    open_study(root, {"config": recorded})
    assert open_study(root, {"config": config}) == root
    config["train"]["policy"]["compile"] = True  # a speed-only setting (aqf.typed_config.SPEED_ONLY_KEYS)
    assert open_study(root, {"config": config}) == root
    config["policy"]["head"]["noise_draws"] = 2
    with pytest.raises(AQFError, match=r"config.policy.head.noise_draws: 8 -> 2"):
        open_study(root, {"config": config})


def test_seed_interval_and_pooled_rates_at_their_unit():
    s = seed_interval([0.2, 0.4, 0.6])
    h = stats.t.ppf(0.975, 2) * stats.tstd([0.2, 0.4, 0.6]) / math.sqrt(3)
    assert s.value == pytest.approx(0.4) and s.hi - s.value == pytest.approx(h) and s.units == 3
    assert s.unit == "seeds" and s.method == "student_t"
    one = seed_interval([0.5])
    assert one.value == 0.5 and math.isnan(one.lo)
    # one outcome per episode: Wilson over the pooled episodes
    p = pooled_rate([{"k": 3, "n": 10}, {"k": 7, "n": 10}])
    assert (p["k"], p["n"], p["value"]) == (10, 20, 0.5) and 0.29 < p["lo"] < 0.5 < p["hi"] < 0.71
    assert p["interval_method"] == "wilson" and p["unit"] == "episodes"
    # step rates: the clusters of every scenario, resampled within their scenario
    a = {"k": 6, "n": 12, "unit": "episodes", "clusters": [[6, 6], [0, 6]]}
    b = {"k": 3, "n": 12, "unit": "episodes", "clusters": [[1, 6], [2, 6]]}
    q = pooled_rate([a, b], ["door", "chair"])
    assert q["k"] == 9 and q["n"] == 24 and q["interval_method"] == "cluster_bootstrap" and q["units"] == 4
    assert [c[2] for c in q["clusters"]] == ["door", "door", "chair", "chair"]


def test_across_seed_intervals_are_never_narrower_than_the_pooled_counts_and_stay_in_0_1(tmp_path):
    from aqf.reproduce.aggregate import across_seeds
    from aqf.reproduce.report_figures import seed_success_bars

    same = across_seeds([{"k": 0, "n": 8}, {"k": 0, "n": 8}, {"k": 0, "n": 8}])
    assert same["seed"]["lo"] == 0.0 and same["seed"]["hi"] == pytest.approx(same["hi"]) and same["hi"] > 0.1
    wide = across_seeds([{"k": 0, "n": 8}, {"k": 8, "n": 8}])
    assert wide["seed"]["lo"] == 0.0 and wide["seed"]["hi"] == 1.0 and wide["seed"]["units"] == 2
    assert wide["per_seed"] == [0.0, 1.0]
    assert across_seeds([None, None]) is None
    png = seed_success_bars(
        {"DF": {"Door": same, "Chair": wide}, "AQF": {"Door": wide, "Chair": same}}, "given", tmp_path / "bars.png"
    )
    assert png.is_file() and png.stat().st_size > 1000


def _clustered(k_per_episode: list[int], steps: int = 10) -> dict:
    """A step rate of len(k_per_episode) episodes of ``steps`` steps (k events in each)."""
    k = sum(k_per_episode)
    n = steps * len(k_per_episode)
    return {
        "k": k,
        "n": n,
        "value": k / n,
        "lo": 0.0,
        "hi": 1.0,
        "unit": "episodes",
        "clusters": [[x, steps] for x in k_per_episode],
    }


def _result(success_k, ood_per_episode, n=8, direction=None, probe=None):
    rate = lambda k: {"k": k, "n": n, "value": k / n, "lo": 0.0, "hi": 1.0}  # noqa: E731
    sc = {
        "success": rate(success_k),
        "instruction_ood": _clustered(ood_per_episode),
        "instruction_direction": _clustered(direction or [5] * n),
        "action_direction": _clustered([5] * n),
        "endings": {
            "success": success_k,
            "stopped_by_instruction": n - success_k,
            "stopped_still": 0,
            "timeout": 0,
            "failed": 0,
            "with_collision": 1,
        },
    }
    items = [[x, 8, "directional_control"] for x in (probe or [4] * n)]
    pr = {"k": sum(c[0] for c in items), "n": 8 * len(items), "unit": "items", "clusters": items}
    pr["value"] = pr["k"] / pr["n"]
    probes = {"overall": {"correctness": pr, "correct_collision_free": pr}, "families": {}}
    return {
        "closed_loop": {"generated": {"door_obstacle": sc, "chair_turn_around": sc}, "given": {"door_obstacle": sc}},
        "probes": probes,
    }


def _analysis(df_cos, aqf_cos, diff):
    est = lambda v: {
        "value": v,
        "lo": v - 0.01,
        "hi": v + 0.01,
        "interval_method": "row_bootstrap",  # noqa: E731
        "unit": "rows",
        "units": 64,
    }
    return {
        "estimates": {
            "runs": {
                "direct_fusion": {"action_repr_cosine": est(df_cos)},
                "action_qformer": {"action_repr_cosine": est(aqf_cos)},
            },
            "differences": {"action_qformer-direct_fusion": {"action_repr_cosine": diff}},
            "baselines": {"direct_fusion": {"action_repr_cosine": {"img_repr_cosine": 0.998}}},
        },
        "distinction": {},
        "rewriting": {
            "direct_fusion/full_update": {"subspace": {"effective_rank": 40.0}, "group_shares": {"boundary": 0.7}},
            "action_qformer/full_update": {"subspace": {"effective_rank": 30.0}, "group_shares": {"boundary": 0.8}},
        },
    }


def test_claims_are_judged_by_the_interval_of_the_difference():
    nums = study_numbers({"direct_fusion": [_result(0, [10] * 40, 40)], "action_qformer": [_result(30, [0] * 40, 40)]})
    assert nums["action_qformer"]["success_generated"]["k"] == 60
    assert nums["direct_fusion"]["instruction_ood"]["value"] == 1
    assert nums["direct_fusion"]["endings_generated"]["stopped_by_instruction"] == 80
    diff = {"value": -0.1, "lo": -0.15, "hi": -0.05, "interval_method": "row_bootstrap", "unit": "rows", "units": 64}
    rows = {r["key"]: r for r in C.evaluate_claims(nums, [_analysis(0.5, 0.4, diff)])}
    assert rows["success_generated"]["status"] == C.STATUS_REPRODUCED
    assert rows["success_generated"]["difference"]["interval_method"] == "newcombe"
    assert rows["instruction_ood"]["status"] == C.STATUS_REPRODUCED
    assert rows["instruction_ood"]["difference"]["interval_method"] == "cluster_bootstrap"
    assert rows["instruction_direction"]["status"] == C.STATUS_NOT_SEPARATED  # equal: no difference
    assert rows["action_repr_cosine"]["status"] == C.STATUS_REPRODUCED  # lower, separated over rows
    # an analysis without estimates (a study from before them) has no interval: not separated
    assert rows["effective_rank"]["status"] == C.STATUS_NOT_SEPARATED
    assert rows["effective_rank"]["difference"]["value"] == pytest.approx(-10.0)
    assert rows["success_generated"]["paper"] == {"direct_fusion": 0.188, "action_qformer": 0.563}
    assert C.evaluate_claims({}, [])[0]["status"] == C.STATUS_MISSING
    statuses = {r["status"] for r in C.evaluate_claims(nums, [])}
    assert statuses <= set(C.STATUSES) and not any("direction" in s for s in statuses)
    # a small positive difference is "not separated", never "same direction"
    close = study_numbers({"direct_fusion": [_result(3, [0] * 40, 40)], "action_qformer": [_result(5, [0] * 40, 40)]})
    r = {r["key"]: r for r in C.evaluate_claims(close, [])}["success_generated"]
    assert r["status"] == C.STATUS_NOT_SEPARATED and r["difference"]["value"] > 0
    assert C.signed(r["difference"], True).startswith("+5.0 points [")
    # the paper's reverse with a separated difference is a measured contradiction
    reverse = study_numbers(
        {"direct_fusion": [_result(35, [0] * 40, 40)], "action_qformer": [_result(5, [0] * 40, 40)]}
    )
    assert {r["key"]: r for r in C.evaluate_claims(reverse, [])}["success_generated"]["status"] == C.STATUS_OPPOSITE
    reverse_close = study_numbers(
        {"direct_fusion": [_result(5, [0] * 40, 40)], "action_qformer": [_result(3, [0] * 40, 40)]}
    )
    rc = {r["key"]: r for r in C.evaluate_claims(reverse_close, [])}["success_generated"]
    assert rc["status"] == C.STATUS_NOT_SEPARATED and rc["difference"]["value"] < 0


def test_clustered_step_rates_are_not_separated_by_their_step_count_alone():
    """Two models whose direction rates differ by 10 points over 40 x 10 steps: per-step Wilson
    intervals would not overlap, but the steps come in all-or-nothing episodes, so the cluster
    bootstrap over 80 episodes does not separate them."""
    df = _result(0, [0] * 40, 40, direction=[10] * 16 + [0] * 24)  # 40% of steps, 16 of 40 episodes
    aqf = _result(0, [0] * 40, 40, direction=[10] * 20 + [0] * 20)  # 50%
    nums = study_numbers({"direct_fusion": [df], "action_qformer": [aqf]})
    row = {r["key"]: r for r in C.evaluate_claims(nums, [])}["instruction_direction"]
    from aqf.stats import wilson_interval

    lo_a, hi_a = wilson_interval(320, 800)
    lo_b, hi_b = wilson_interval(400, 800)
    assert hi_a < lo_b  # what the study used to call separated
    assert row["status"] == C.STATUS_NOT_SEPARATED
    assert row["ours"]["direct_fusion"]["interval_method"] == "cluster_bootstrap"
    assert row["ours"]["direct_fusion"]["units"] == 80


def test_claims_across_seeds_use_the_seed_level_interval():
    per = lambda k: [_result(k, [0] * 40, 40)]  # noqa: E731
    nums = study_numbers({"direct_fusion": per(5) + per(7) + per(6), "action_qformer": per(30) + per(33) + per(28)})
    row = {r["key"]: r for r in C.evaluate_claims(nums, [])}["success_generated"]
    assert row["ours"]["direct_fusion"]["unit"] == "seeds" and row["difference"]["interval_method"] == "welch_t"
    assert row["per_seed"]["direct_fusion"] == [5 / 40, 7 / 40, 6 / 40]
    assert row["status"] == C.STATUS_REPRODUCED


def test_claims_json_and_headline_carry_every_claim(tmp_path):
    from aqf.reproduce.claim_baselines import claim_baselines
    from aqf.reproduce.report_claims import claims_json, headline_section
    from aqf.reproduce.report_format import MarkdownDoc

    nums = study_numbers({"direct_fusion": [_result(3, [0] * 40, 40)], "action_qformer": [_result(5, [0] * 40, 40)]})
    left = {"door_obstacle": {"success": {"k": 0, "n": 40}, "instruction_direction": _clustered([3] * 40)}}
    base = claim_baselines({"always turn left": {"generated": left}}, None, [_analysis(0.5, 0.4, None)])
    rows = C.evaluate_claims(nums, [_analysis(0.5, 0.4, None)], base)
    out = claims_json(rows, nums, [0], "tiny")
    assert [c["key"] for c in out["claims"]] == list(C.CLAIM_KEYS) and len(out["claims"]) == 8
    for c in out["claims"]:
        assert {"value", "lo", "hi", "interval_method", "unit", "status", "baselines"} <= set(c)
        assert c["status"] in C.STATUSES
    sg = next(c for c in out["claims"] if c["key"] == "success_generated")
    assert sg["baselines"][0]["name"] == "always turn left" and sg["baselines"][0]["kind"] == "trivial"
    cos = next(c for c in out["claims"] if c["key"] == "action_repr_cosine")
    assert cos["baselines"][0]["value"] == 0.998
    assert out["rule"].startswith("A claim's verdict") and out["endings"]["direct_fusion"]["generated"]["success"] == 6
    doc = MarkdownDoc(tmp_path)
    headline_section(doc, rows, nums, ["## 1. Headline", ""])
    text = doc.text()
    assert text.count("\n| ") >= 9 and "same direction" not in text and "Verdict rule" in text
    assert "always turn left: 0.0%" in text and "stopped short" in text


def test_html_embeds_every_figure(tmp_path):
    from PIL import Image

    Image.new("RGB", (4, 4), (255, 0, 0)).save(tmp_path / "a.png")
    page = render_html("# T\n\n| x | y |\n|---|---|\n| 1 | 2 |\n\n![fig](a.png)\n\n![gone](b.png)\n", tmp_path, "T")
    assert "<table>" in page and 'src="data:image/png;base64,' in page and "missing figure b.png" in page
    assert 'src="a.png"' not in page
