"""The probes' trivial baselines: the chunk geometry, and their rates on real probe items with the
probes' own rules (an oracle that aims at the named object meets the rule; instruction-blind chunks
get the rates their geometry allows); the tables show them."""

import numpy as np
import pytest

from aqf.eval.configuration_eval import ProbeConfig
from aqf.eval.probe_baselines import (
    BLIND,
    SIDE_WORD_BEARING_DEG,
    baseline_chunks,
    line_chunk,
    probe_baselines,
    side_word_bearing_deg,
)
from aqf.eval.probes import PAPER_FAMILIES, probe_items, probe_metrics, score_sample, target_object, target_side
from aqf.eval.tables import probe_baseline_table, results_csv, results_markdown


def test_line_chunk_geometry():
    c = line_chunk(np.pi / 2, 8, 0.25)
    assert c.shape == (8, 4)
    np.testing.assert_allclose(c[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(c[:, 1], 0.25 * np.arange(1, 9))  # left is +y
    np.testing.assert_allclose(c[:, 2:], np.tile([[0.0, 1.0]], (8, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.diff(line_chunk(0.3, 5, 0.2)[:, :2], axis=0), axis=1), 0.2)
    with pytest.raises(ValueError):
        line_chunk(0.0, 0, 0.25)


@pytest.fixture(scope="module")
def items():
    pcfg = ProbeConfig(views=2, scene_seeds=[0], domains=["train"])
    return pcfg, probe_items(pcfg)


def test_object_baselines_one_chunk_per_object_and_the_oracle_meets_the_rule(items):
    pcfg, its = items
    obj = [it for it in its if it.family in ("object_grounding", "object_located")]
    assert {it.family for it in obj} == {"object_grounding", "object_located"}
    for it in obj:
        chunks = baseline_chunks(it, 8, 0.25)
        n_objects = sum(k.startswith("endpoint_") for k in it.scene.regions)
        assert len(chunks["random_object"]) == n_objects >= 3
        assert score_sample(it, chunks["aim_at_target"][0], pcfg)["correct"]
        # exactly one of the per-object chunks is the target's
        assert sum(score_sample(it, c, pcfg)["correct"] for c in chunks["random_object"]) == 1
    other = next(it for it in its if it.family == "directional_control")
    assert set(baseline_chunks(other, 8, 0.25)) == {"straight", "left", "right"}


def test_probe_baselines_rates(items):
    pcfg, its = items
    base = probe_baselines(its, pcfg)
    assert set(base) == {"directional_control", "object_grounding", "motion_templates", "object_located"}
    dc, og, mt = (base[f] for f in ("directional_control", "object_grounding", "motion_templates"))
    # half of the directional instructions say left: a blind side chunk meets half, straight none
    assert dc["rates"]["left"]["value"] == pytest.approx(0.5) and dc["rates"]["straight"]["value"] == 0.0
    assert dc["best_blind"] in ("left", "right")
    # an object at random: one hit per item over all of its objects
    rnd = og["rates"]["random_object"]
    assert rnd["k"] == sum(it.family == "object_grounding" for it in its)
    assert og["rates"]["aim_at_target"]["value"] == 1.0
    assert og["best_blind"] in BLIND and og["best_blind"] != "aim_at_target"
    assert mt["rates"]["straight"]["value"] == pytest.approx(0.5)  # 2 of the 4 motion instructions go straight
    # the side word's frame-blind line exists only where the words say the side
    assert "side_word_line" not in og["rates"] and "side_word_line" in base["object_located"]["rates"]
    # the strict score: a chunk that meets the rule through a forbidden region does not count
    for fam in base.values():
        for name, r in fam["rates"].items():
            assert fam["rates_collision_free"][name]["k"] <= r["k"]
        assert fam["best_blind_collision_free"] in BLIND

    sample = {"family": "object_grounding", "domain": "train", "representative": True, "correct": True}
    sample |= {"scene": "s", "view": 0, "instruction": "move towards the chair", "target": 0}
    res = {
        "model": "m",
        "probes": {**probe_metrics([{**sample, "collision": False, "quality": 1.0}]), "baselines": base},
    }
    table = probe_baseline_table([res])
    assert "at the named object (oracle)" in table and "| Object grounding | " in table
    assert "### Probe baselines" in results_markdown([{**res, "checkpoint": "c"}])
    assert "Baseline: aim_at_target,probes,given,object_grounding,correctness,1.0" in results_csv([res])
    assert probe_baseline_table([{"model": "m"}]) == ""


def test_object_located_names_the_side_the_labeler_would(items):
    """The located family is the grounding family's items with the side word of the target's
    centre (15-degree rule): same scenes, poses, targets and task; only the words differ."""
    pcfg, its = items
    bare = [it for it in its if it.family == "object_grounding"]
    located = [it for it in its if it.family == "object_located"]
    assert len(bare) == len(located)
    words = {"left": "on the left", "right": "on the right", "straight": "ahead"}
    sides = set()
    for b, lo in zip(bare, located):
        assert (b.scene.name, b.view, b.target, b.task) == (lo.scene.name, lo.view, lo.target, lo.task)
        obj = target_object(lo)
        x, y = lo.pose.xy
        local = np.array(obj.center) - np.array([x, y])
        c, s = np.cos(-lo.pose.yaw), np.sin(-lo.pose.yaw)
        deg = np.rad2deg(np.arctan2(s * local[0] + c * local[1], c * local[0] - s * local[1]))
        side = "straight" if abs(deg) <= 15 else ("left" if deg > 0 else "right")
        assert target_side(lo.pose, obj) == side
        assert lo.instruction == f"{b.instruction} {words[side]}"
        sides.add(side)
        # the frame-blind line at the side word's bearing
        (line,) = baseline_chunks(lo, 8, 0.25)["side_word_line"]
        sign = {"left": 1, "straight": 0, "right": -1}[side]
        np.testing.assert_allclose(np.arctan2(line[-1, 1], line[-1, 0]), sign * np.deg2rad(SIDE_WORD_BEARING_DEG))
    assert len(sides) >= 2  # the views see targets on more than one side
    # the default bearing is the one the shipped camera and thresholds give
    assert side_word_bearing_deg(15.0, 79.0) == pytest.approx(SIDE_WORD_BEARING_DEG, abs=0.3)


def test_overall_pools_the_paper_families_only():
    """``object_located`` is a diagnostic: its samples do not move ``overall``."""
    row = {"domain": "train", "representative": True, "collision": False, "quality": 1.0}
    row |= {"scene": "s", "view": 0, "instruction": "i", "target": 0}
    paper = [{**row, "family": f, "correct": True} for f in PAPER_FAMILIES]
    extra = [{**row, "family": "object_located", "correct": False}] * 5
    m = probe_metrics(paper + extra)
    assert m["overall"]["samples"] == 3 and m["overall"]["correctness"]["value"] == 1.0
    assert m["families"]["object_located"]["correctness"]["value"] == 0.0


def test_probe_rates_are_over_items_and_score_collisions():
    """8 samples of one item are one unit: 4 items of 8 all-correct or all-wrong samples give the
    interval of 4 units, not of 32 samples; correct-and-collision-free drops the colliding ones."""
    rows = []
    for item in range(4):
        for k in range(8):
            rows.append(
                {
                    "family": "directional_control",
                    "domain": "train",
                    "scene": "s",
                    "view": item,
                    "instruction": "turn left",
                    "target": "left",
                    "sample": k,
                    "representative": k == 0,
                    "correct": item < 2,
                    "collision": item == 0 and k < 4,
                    "quality": 1.0,
                }
            )
    m = probe_metrics(rows)["families"]["directional_control"]
    c = m["correctness"]
    assert (c["k"], c["n"], c["units"], c["unit"]) == (16, 32, 4, "items")
    assert c["interval_method"] == "cluster_bootstrap" and c["hi"] - c["lo"] > 0.5  # 4 units, not 32
    assert sorted(x[0] for x in c["clusters"]) == [0, 0, 8, 8]
    strict = m["correct_collision_free"]
    assert (strict["k"], strict["n"]) == (12, 32)
    assert m["collision"]["k"] == 4
    assert m["representative_correctness"]["interval_method"] == "wilson"
