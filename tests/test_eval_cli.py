"""``aqf eval closed-loop | probes | compare`` and ``aqf bench inference`` on a small untrained
policy: every output is written and readable, a re-run resumes, bad input is refused clearly."""

import json

import pytest
from PIL import Image

from aqf.cli import main
from small import SMALL_MODEL, save_small_policy

FAST = [
    "eval.closed_loop.max_control_steps=2",
    "eval.closed_loop.max_new_tokens=5",
    "eval.closed_loop.num_samples=3",
    "eval.probes.views=1",
    "eval.probes.scene_seeds=[0]",
    "eval.probes.num_samples=3",
]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return save_small_policy(tmp_path_factory.mktemp("ckpt") / "run" / "policy", [])


def _sets(items):
    return sum((["--set", s] for s in items), [])


def test_closed_loop_probes_and_compare_write_every_output(checkpoint, tmp_path, capsys):
    out = tmp_path / "ev"
    args = [
        "eval",
        "closed-loop",
        "--checkpoint",
        str(checkpoint),
        "--out",
        str(out),
        "--scenarios",
        "door_obstacle,table_sharp_turn",
        "--episodes",
        "1",
        "--no-progress",
        "--name",
        "small",
    ] + _sets(FAST)  # a policy folder keeps no evaluation settings: the evaluation brings its own
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "| small | Door (obstacle) |" in printed and "Instruction OOD Rate" in printed
    for mode in ("generated", "given"):
        for sc in ("door_obstacle", "table_sharp_turn"):
            d = out / "closed_loop" / mode / sc
            eps = json.loads((d / "episodes.json").read_text())["episodes"]
            steps = [json.loads(x) for x in (d / "steps.jsonl").read_text().splitlines()]
            assert len(eps) == 1 and 1 <= len(steps) <= 2
            assert {"pose", "instruction", "ood", "trajectory", "samples", "timings_ms", "oracle_instruction"} <= set(
                steps[0]
            )
    res = json.loads((out / "results.json").read_text())
    assert set(res["closed_loop"]) == {"generated", "given"} and res["model"] == "small"
    md = (out / "results.md").read_text()
    assert "### Raw counts" in md and "Given: Task Success" in md
    assert "model,section,mode,group,metric" in (out / "results.csv").read_text()
    figs = {p.name for p in (out / "figures").iterdir()}
    assert "bars_success_generated.png" in figs and "rollout_generated_door_obstacle_0.gif" in figs
    assert any(n.startswith("overlay_given_table_sharp_turn") for n in figs)
    for n in figs:
        with Image.open(out / "figures" / n) as im:
            assert im.size[0] > 100

    # a re-run finds every block complete and changes nothing
    stamp = (out / "closed_loop" / "given" / "door_obstacle" / "episodes.json").stat().st_mtime_ns
    assert main(args) == 0
    assert (out / "closed_loop" / "given" / "door_obstacle" / "episodes.json").stat().st_mtime_ns == stamp
    # other settings in the same folder are refused
    assert main([a if a != "1" else "2" for a in args]) == 2
    assert "other settings" in capsys.readouterr().err

    assert (
        main(
            ["eval", "probes", "--checkpoint", str(checkpoint), "--out", str(out), "--no-progress", "--name", "small"]
            + _sets(FAST)
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "Directional control" in printed and "baselines, scored with the same rules" in printed
    res = json.loads((out / "results.json").read_text())
    assert set(res["probes"]["families"]) == {
        "directional_control",
        "object_grounding",
        "motion_templates",
        "object_located",
    }
    assert "## Fixed-instruction probes" in (out / "results.md").read_text()
    base = res["probes"]["baselines"]
    assert base["object_grounding"]["rates"]["aim_at_target"]["value"] == 1.0
    assert "### Probe baselines" in (out / "results.md").read_text()
    # a folder scored before the baselines existed gets them on a rerun, its samples untouched
    pm = out / "probes" / "metrics.json"
    old = {k: v for k, v in json.loads(pm.read_text()).items() if k != "baselines"}
    pm.write_text(json.dumps(old))
    samples = (out / "probes" / "samples.jsonl").read_bytes()
    rerun = ["eval", "probes", "--checkpoint", str(checkpoint), "--out", str(out), "--no-progress", "--name", "small"]
    assert main(rerun + _sets(FAST)) == 0
    again = json.loads(pm.read_text())
    assert again["baselines"] == base and again["families"] == old["families"]
    assert (out / "probes" / "samples.jsonl").read_bytes() == samples
    assert (out / "figures" / "probe_object_grounding_0.png").is_file()
    assert (out / "figures" / "bars_probe_correctness.png").is_file()
    # the summary numbers went to the default tracker (TensorBoard) as well
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(out / "logs" / "summary"))
    ev.Reload()
    tags = ev.Tags()["scalars"]
    assert any(t.startswith("closed_loop/given/door_obstacle/success") for t in tags), tags
    assert any(t.startswith("probes/overall/correctness") for t in tags), tags

    cmp_dir = tmp_path / "cmp"
    assert main(["eval", "compare", str(out), str(out), "--out", str(cmp_dir)]) == 0
    cmp = json.loads((cmp_dir / "compare.json").read_text())
    assert len(cmp["results"]) == 2 and cmp["results"][0]["model"] != cmp["results"][1]["model"]
    assert (cmp_dir / "figures" / "compare_bars_success_given.png").is_file()
    assert "Comparison" in (cmp_dir / "compare.md").read_text()


def test_bad_input_is_refused_with_a_clear_message(checkpoint, tmp_path, capsys):
    base = ["eval", "closed-loop", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "x"), "--no-progress"]
    base += _sets(FAST)
    assert main(base + ["--scenarios", "kitchen_party"]) == 2
    assert "unknown scenario 'kitchen_party'" in capsys.readouterr().err
    assert main(base + ["--scenarios", "objectnav"]) == 2
    assert "not a closed-loop test scenario" in capsys.readouterr().err
    assert main(["eval", "closed-loop", "--checkpoint", str(checkpoint / "backbone"), "--no-progress"]) == 2
    assert "not a policy checkpoint" in capsys.readouterr().err
    assert main(["eval", "probes", "--checkpoint", str(tmp_path), "--no-progress"]) == 2
    assert "not a policy checkpoint" in capsys.readouterr().err
    assert main(base + ["--preset", "paper"]) == 2
    err = capsys.readouterr().err
    assert "incompatible with this checkpoint" in err and "sim.camera.width" in err
    assert main(base + ["--set", "eval.closed_loop.envs=0"]) == 2
    assert "eval.closed_loop.envs must be >= 1" in capsys.readouterr().err
    assert (
        main(
            [
                "eval",
                "probes",
                "--checkpoint",
                str(checkpoint),
                "--out",
                str(tmp_path / "y"),
                "--families",
                "juggling",
                "--no-progress",
            ]
        )
        == 2
    )
    assert "unknown probe family 'juggling'" in capsys.readouterr().err
    assert main(["eval", "compare", str(tmp_path), "--out", str(tmp_path / "c")]) == 2
    assert "not an evaluation folder" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing written for refused runs


def test_bench_inference_reports_both_interfaces(tmp_path, capsys):
    out = tmp_path / "b.json"
    args = [
        "bench",
        "inference",
        "--episodes",
        "1",
        "--envs",
        "1",
        "--single-env-steps",
        "3",
        "--no-variants",
        "--eager",
        "--json",
        str(out),
    ] + _sets(SMALL_MODEL + FAST)
    assert main(args) == 0
    res = json.loads(out.read_text())
    for m in ("df", "aqf"):
        assert res[f"{m}_control_steps"] >= 1 and res[f"{m}_control_steps_per_s"] > 0
        assert res[f"{m}_ms_diffusion_sampling"] > 0 and res[f"{m}_ms_lm_prefill"] > 0
        assert res[f"{m}_trained"] is False
        # one robot's loop: no oracle in its stages
        assert res[f"{m}_single_env_control_steps_per_s"] > 0 and "oracle" not in res[f"{m}_single_env_ms"]
        assert res[f"{m}_single_env_ms"]["diffusion_sampling"] > 0
    assert res["single_env_control_steps_per_s"] == min(
        res["df_single_env_control_steps_per_s"], res["aqf_single_env_control_steps_per_s"]
    )
    assert {"aqf_control_steps_per_s", "single_env_control_steps_per_s"} <= set(res["targets_met"])
    assert "control_steps_per_s" in capsys.readouterr().out


def test_sampler_sweep_writes_a_point_per_setting_and_resumes(checkpoint, tmp_path, capsys):
    out = tmp_path / "sweep"
    args = [
        "eval",
        "sampler-sweep",
        "--checkpoint",
        str(checkpoint),
        "--out",
        str(out),
        "--steps",
        "2,1",
        "--samples",
        "1,2",
        "--scenarios",
        "door_obstacle,chair_turn_around",
        "--episodes",
        "1",
        "--no-progress",
    ] + _sets(FAST)
    assert main(args) == 0
    assert "| DDIM steps | samples | success |" in capsys.readouterr().out
    res = json.loads((out / "sweep.json").read_text())
    assert [(p["ddim_steps"], p["samples"]) for p in res["points"]] == [(1, 1), (1, 2), (2, 1), (2, 2)]
    for p in res["points"]:
        assert (
            p["episodes"] == 2
            and p["success"]["n"] == 2
            and set(p["by_scenario"]) == {"door_obstacle", "chair_turn_around"}
        )
        assert p["action_direction"]["n"] == p["control_steps"] >= 2  # given mode: every step judged
        assert p["ms_diffusion_sampling_per_control_step"] > 0
    assert (out / "sweep.md").read_text().count("\n| ") == 5  # header + 4 points
    with Image.open(out / "sweep.png") as im:
        assert im.size[0] > 300
    # a re-run finds every point done and rewrites only the summary
    stamp = (out / "points" / "steps2_samples2.json").stat().st_mtime_ns
    assert main(args) == 0
    assert (out / "points" / "steps2_samples2.json").stat().st_mtime_ns == stamp
    # an interrupted point reruns only its missing scenario block
    pt = out / "points" / "steps1_samples1"
    (out / "points" / "steps1_samples1.json").unlink()
    (pt / "door_obstacle.json").unlink()
    kept = (pt / "chair_turn_around.json").stat().st_mtime_ns
    assert main(args) == 0
    assert (pt / "door_obstacle.json").is_file() and (pt / "chair_turn_around.json").stat().st_mtime_ns == kept
    again = json.loads((out / "sweep.json").read_text())["points"][0]
    timing = ("seconds", "ms_diffusion_sampling_per_control_step")
    assert {k: v for k, v in again.items() if k not in timing} == {
        k: v for k, v in res["points"][0].items() if k not in timing
    }  # deterministic
    # another checkpoint's sweep in the same folder, or a bad grid, is refused; nothing is written
    other = save_small_policy(tmp_path / "other" / "policy", ["policy.interface=direct_fusion"])
    assert main([a if a != str(checkpoint) else str(other) for a in args]) == 2
    assert "other settings" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([a if a != "2,1" else "0,2" for a in args])
    assert "must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "other" / "sampler-sweep").exists()
