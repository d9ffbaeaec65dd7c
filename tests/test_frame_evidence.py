"""What the frame explains (goal visibility, label/evidence agreement), the backbone's direction
scores, and the refusal of data labeled differently from the run's configuration."""

import json

import numpy as np
import pytest

from aqf.config import load_config
from aqf.data.evidence import direction_scores, evidence_stats, goal_side, row_context
from aqf.data.grammar import direction, parse
from aqf.data.provenance import LabelingMismatchError, check_labeling, labeling_identity


def _row(direction_, visible, category="fridge"):
    return {"direction": direction_, "object_category": category, "visible_objects": visible}


def _vis(category, bearing_deg, pixels=500, distance=2.0, color="white", object_id=1):
    return {
        "category": category,
        "bearing": float(np.radians(bearing_deg)),
        "pixels": pixels,
        "distance": distance,
        "color": color,
        "object_id": object_id,
    }


def test_perception_rule_by_hand():
    from aqf.data.evidence import perception_rule

    rows = [
        _row("stop", [_vis("fridge", 0, distance=0.8)]),  # near: stop (hit)
        _row("left", [_vis("fridge", 30, distance=3.0)]),  # visible on the left (hit)
        _row("straight", [_vis("fridge", 30, distance=3.0)]),  # visible on the left (miss)
        _row("left", []),
        _row("left", []),
        _row("right", []),
    ]  # not in view: the most common, left
    r = perception_rule(rows)
    assert r["default"] == "left" and r["accuracy"] == pytest.approx(4 / 6)
    assert r["predictions"] == ["stop", "left", "left", "left", "left", "left"]
    assert r["groups"] == ["goal near", "goal visible", "goal visible"] + ["goal not visible"] * 3


def test_accuracy_by_goal_evidence_puts_a_model_beside_the_perfect_perceiver_per_group():
    from aqf.data.evidence import accuracy_by_goal_evidence
    from aqf.reproduce.report_setup import competence_markdown

    rows = [
        _row("stop", [_vis("fridge", 0, distance=0.8)]),
        _row("left", [_vis("fridge", 30, distance=3.0)]),
        _row("straight", [_vis("fridge", 30, distance=3.0)]),
        _row("left", []),
        _row("left", [_vis("chair", -30)]),  # a chair is not the goal: not in view
        _row("right", []),
    ]
    got = accuracy_by_goal_evidence(rows, ["straight", "left", "straight", "right", None, "right"])
    assert list(got) == ["goal not visible", "goal visible", "goal near"]
    blind, seen, near = got["goal not visible"], got["goal visible"], got["goal near"]
    assert blind["rows"] == 3 and blind["direction_accuracy"] == pytest.approx(1 / 3)  # only "right" hit
    assert blind["perception_rule_accuracy"] == pytest.approx(2 / 3)  # always the blind majority, left
    assert blind["majority_direction"] == "left" and blind["majority_direction_baseline"] == pytest.approx(2 / 3)
    assert seen["direction_accuracy"] == 1.0 and seen["perception_rule_accuracy"] == 0.5
    assert near == {
        "rows": 1,
        "direction_accuracy": 0.0,
        "perception_rule_accuracy": 1.0,
        "majority_direction": "stop",
        "majority_direction_baseline": 1.0,
    }
    report = direction_scores(
        [r["direction"] for r in rows], ["straight", "left", "straight", "right", None, "right"], [False] * 6
    )
    report["by_goal_evidence"] = got
    table = competence_markdown({"val": report})
    assert "| val | goal not visible | 3 | 33.3% | 66.7% | 66.7% (left) |" in table


def test_evidence_stats_by_hand():
    rows = [
        _row("left", [_vis("fridge", 30)]),  # visible, agrees
        _row("right", [_vis("fridge", 30)]),  # visible, disagrees
        _row("straight", [_vis("fridge", 5), _vis("fridge", -40, pixels=100, object_id=2)]),  # largest: ahead
        _row("stop", [_vis("fridge", 0)]),  # visible, not lateral
        _row("left", [_vis("chair", 30)]),  # goal not visible
        _row("straight", []),
    ]
    s = evidence_stats(rows)
    assert s["rows"] == 6 and s["goal_visible_rows"] == 4 and s["goal_visible_share"] == pytest.approx(4 / 6)
    assert s["lateral_goal_visible_rows"] == 3 and s["label_evidence_agreement"] == pytest.approx(2 / 3)
    assert s["majority_direction"] in ("left", "straight") and s["majority_direction_share"] == pytest.approx(2 / 6)
    assert goal_side([_vis("fridge", -40)], "fridge") == "right" and goal_side([], "fridge") is None


def test_direction_scores_by_hand():
    labels = ["left", "left", "straight", "straight", "straight", "stop"]
    pred = ["left", "right", "straight", None, "straight", "stop"]
    s = direction_scores(labels, pred, [False, False, False, True, False, False])
    assert s["direction_accuracy"] == pytest.approx(4 / 6)
    assert s["majority_direction"] == "straight" and s["majority_direction_baseline"] == pytest.approx(3 / 6)
    assert s["ood_rate"] == pytest.approx(1 / 6) and s["unresolved_rate"] == pytest.approx(1 / 6)
    assert s["confusion"]["left"]["right"] == 1 and s["confusion"]["straight"]["none"] == 1
    assert s["per_direction_accuracy"]["left"] == 0.5 and s["per_direction_accuracy"]["stop"] == 1.0
    assert sum(sum(r.values()) for r in s["confusion"].values()) == 6


def test_object_templates_resolve_through_the_rows_visible_objects():
    ctx = row_context([_vis("fridge", 35), _vis("door", -30, color="oak", object_id=4)])
    assert direction(parse("move towards the fridge"), ctx) == "left"
    assert direction(parse("go through the doorway"), ctx) == "right"
    assert direction(parse("follow the hallway"), ctx) == "straight"
    assert direction(parse("move towards the bed"), ctx) is None  # not in view: unresolved


def test_dataset_labeled_otherwise_is_refused_naming_the_difference():
    cfg = load_config("tiny")
    same = {"identity": {"labeling": labeling_identity(cfg.data)}}
    check_labeling(same, cfg.data, "D")  # the same labeling: accepted
    check_labeling({"identity": {"source": "/habitat/rec"}}, cfg.data, "D")  # imported: its own labels
    with pytest.raises(LabelingMismatchError, match="labeling version 1"):
        check_labeling({"identity": {"split": "train"}}, cfg.data, "D")
    other = load_config("tiny", ["data.labeler.horizon_steps=4", "data.episodes.scenarios={objectnav: 1}"])
    with pytest.raises(
        LabelingMismatchError, match=r"episodes\.scenarios .*labeler\.horizon_steps \(dataset 4, run None\)"
    ):
        check_labeling({"identity": {"labeling": labeling_identity(other.data)}}, cfg.data, "D")


def test_policy_and_backbone_runs_refuse_old_data_before_writing(tmp_path):
    from aqf.data.generate import generate_split
    from aqf.train.pretrain_backbone import pretrain_backbone
    from aqf.train.train_policy import train_policy
    from small import SMALL_DATA, SMALL_MODEL

    data = tmp_path / "data"
    generate_split("train", 1, data, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    m = json.loads((data / "aqf_dataset.json").read_text())
    del m["identity"]["labeling"]  # as written before labeling version 2
    (data / "aqf_dataset.json").write_text(json.dumps(m))
    cfg = load_config("tiny", SMALL_MODEL)
    with pytest.raises(LabelingMismatchError, match="labeling version 1"):
        train_policy(data, tmp_path / "run", cfg, steps=1)
    with pytest.raises(LabelingMismatchError, match="labeling version 1"):
        pretrain_backbone(data, tmp_path / "vl", cfg, steps=1)
    assert not (tmp_path / "run").exists() and not (tmp_path / "vl").exists()
