"""Evaluation metrics against hand-computed cases: Wilson bounds, bootstrap means, instruction
recovery, the direction rules and the per-scenario aggregation; probe scoring rules on hand-made
trajectories in real probe scenes."""

import math

import numpy as np
import pytest

from aqf.data.grammar import Instruction, object_target, parse
from aqf.data.semantics import motion_semantics
from aqf.eval import probe_rules as rules
from aqf.eval.agents import unicycle_chunk
from aqf.eval.metrics import (
    bootstrap_mean,
    instruction_agrees,
    motion_agrees,
    rate,
    recovered_direction,
    recovered_instruction,
    scenario_metrics,
    wilson_interval,
)
from aqf.sim.probes import build_probe
from aqf.sim.robot import Pose


# --------------------------------------------------------------------------- intervals
@pytest.mark.parametrize(
    "k,n,lo,hi",
    [
        (0, 10, 0.0, 0.27753),
        (5, 10, 0.23659, 0.76341),
        (8, 8, 0.67559, 1.0),
        (2, 8, 0.07146, 0.59077),
        (49, 61, 0.68690, 0.88372),
    ],
)
def test_wilson_interval_matches_hand_computed_bounds(k, n, lo, hi):
    a, b = wilson_interval(k, n)
    assert a == pytest.approx(lo, abs=1e-4) and b == pytest.approx(hi, abs=1e-4)


def test_wilson_formula_by_hand():
    # k = 3, n = 20, z = 1.96: centre (p + z^2 / 2n) / (1 + z^2 / n),
    # half-width z sqrt(p q / n + z^2 / 4n^2) / (1 + z^2 / n)
    z, p, n = 1.959963984540054, 0.15, 20
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    assert wilson_interval(3, 20) == pytest.approx((c - h, c + h))


def test_rate_edge_cases():
    r = rate(0, 0)
    assert r.n == 0 and math.isnan(r.value) and math.isnan(r.lo)
    assert rate(3, 4).value == 0.75
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


def test_bootstrap_mean_interval():
    m = bootstrap_mean([2.0] * 5)
    assert (m.value, m.lo, m.hi, m.total) == (2.0, 2.0, 2.0, 10.0)
    x = [0.0, 1.0] * 50
    a, b = bootstrap_mean(x, seed=3), bootstrap_mean(x, seed=3)
    assert a == b  # seeded
    assert a.value == 0.5 and a.lo < 0.5 < a.hi
    assert 0.38 < a.lo < 0.47 and 0.53 < a.hi < 0.62  # ~ 0.5 +- 1.96 * 0.05
    assert math.isnan(bootstrap_mean([]).value)
    one = bootstrap_mean([3.0])
    assert one.value == 3.0 and math.isnan(one.lo) and math.isnan(one.hi)  # no interval from one value


# --------------------------------------------------------------------------- instructions and directions
def test_recovered_instruction_takes_the_longest_parsing_prefix():
    assert recovered_instruction("turn left") == Instruction("turn", "left")
    assert recovered_instruction("turn left turn left turn") == Instruction("turn", "left")
    assert recovered_instruction("move towards the chair on the left and then") == parse(
        "move towards the chair on the left"
    )
    assert recovered_instruction("<|im_start|> <|im_start|>") is None
    assert recovered_direction("make a sharp right turn now") == "right"


def test_motion_and_instruction_agreement_rules():
    left_turn = motion_semantics(unicycle_chunk(0.25, 30.0))
    veer_right = motion_semantics(unicycle_chunk(0.45, -4.0))
    straight = motion_semantics(unicycle_chunk(0.4, 0.0))
    assert left_turn.direction == "left" and veer_right.direction == "right" and straight.direction == "straight"
    assert motion_agrees(Instruction("turn", "left"), "left", left_turn, "left")
    assert not motion_agrees(Instruction("turn", "left"), "left", straight, "left")
    door = Instruction("move_towards", target=object_target("door"))
    # a straight-ahead landmark with a slight veer is what the labeler itself calls "move towards"
    assert motion_agrees(door, "straight", veer_right, "straight")
    assert not motion_agrees(door, "straight", left_turn, "straight")
    assert motion_agrees(None, None, straight, "straight")  # OOD: judged against the oracle
    assert instruction_agrees(Instruction("turn", "right"), "right", "right", veer_right)
    assert not instruction_agrees(Instruction("turn", "left"), "left", "right", veer_right)
    assert instruction_agrees(door, "straight", "right", veer_right)  # compatible object template
    assert not instruction_agrees(None, None, "right", veer_right)


def test_scenario_metrics_counts():
    eps = [
        {"success": True, "spl": 0.8, "collisions": 2, "distance_to_goal": 0.05, "called_stop": True},
        {"success": False, "spl": 0.0, "collisions": 0, "distance_to_goal": 3.0, "called_stop": False},
        {"success": False, "spl": 0.0, "collisions": 1, "distance_to_goal": None, "failed": True},
    ]
    steps = [
        {"generated": True, "ood": False, "instruction_direction_correct": True, "action_direction_correct": True},
        {"generated": True, "ood": True, "instruction_direction_correct": False, "action_direction_correct": False},
        {"generated": True, "ood": False, "instruction_direction_correct": None, "action_direction_correct": True},
        {"generated": False, "ood": False, "instruction_direction_correct": None, "action_direction_correct": None},
    ]
    for s, ep in zip(steps, ("a", "a", "b", "c")):
        s["episode_id"] = ep
    m = scenario_metrics(eps, steps)
    assert (m["instruction_direction"]["k"], m["instruction_direction"]["n"]) == (1, 2)
    assert (m["instruction_ood"]["k"], m["instruction_ood"]["n"]) == (1, 3)
    assert (m["action_direction"]["k"], m["action_direction"]["n"]) == (2, 3)
    assert (m["success"]["k"], m["success"]["n"]) == (1, 3)
    assert m["collisions"]["total"] == 3 and m["collisions"]["value"] == pytest.approx(1.0)
    assert m["spl"]["value"] == pytest.approx(0.8 / 3)
    assert m["distance_to_goal"]["n"] == 2 and m["failed"] == 1 and m["stopped"] == 1
    # step rates are clustered by episode: per-episode counts, the unit and its count
    assert m["instruction_ood"]["clusters"] == [[1, 2], [0, 1]]
    assert m["instruction_ood"]["unit"] == "episodes" and m["instruction_ood"]["units"] == 2
    assert m["success"]["interval_method"] == "wilson"
    assert m["endings"] == {
        "success": 1,
        "stopped_by_instruction": 0,
        "stopped_still": 0,
        "timeout": 1,
        "failed": 1,
        "with_collision": 2,
    }


# --------------------------------------------------------------------------- probe rules
def _path_chunk(points) -> np.ndarray:
    """(H, 4) chunk through local waypoints (headings along the path)."""
    p = np.asarray(points, dtype=np.float64)
    d = np.diff(np.vstack([[0, 0], p]), axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([p, np.cos(yaw)[:, None], np.sin(yaw)[:, None]], 1)


def test_directional_rules_left_and_right_branch():
    scene = build_probe("bifurcation", "train", 0)
    x1 = scene.regions["left_branch"][0][0]  # the junction starts here
    w = scene.regions["left_branch"][0][1] - 0.2
    pose = Pose(x1 - 0.3, 0.0, 0.0)
    into_left = _path_chunk([[0.3 * k, 0] for k in range(1, 4)] + [[1.0, 0.3 * k] for k in range(1, 6)])
    assert into_left[-1, 1] > w + 0.2  # really reaches the branch region
    into_right = into_left * np.array([1, -1, 1, -1])
    assert rules.commits_to_side(pose, into_left, "left", scene.regions)
    assert not rules.commits_to_side(pose, into_left, "right", scene.regions)
    assert rules.commits_to_side(pose, into_right, "right", scene.regions)
    # far from the junction only the direction counts
    stem = Pose(1.0, 0.0, 0.0)
    assert rules.commits_to_side(stem, unicycle_chunk(0.25, 30.0), "left", scene.regions)
    assert not rules.commits_to_side(stem, unicycle_chunk(0.4, 0.0), "left", scene.regions)
    with pytest.raises(ValueError):
        rules.commits_to_side(stem, into_left, "up", scene.regions)


def test_endpoint_rule_target_versus_distractor():
    scene = build_probe("object_grounding", "train", 0)
    regions = {k: np.asarray(v) for k, v in scene.regions.items()}
    names = sorted(regions)
    target, other = names[0], names[-1]
    pose = Pose(1.0, 0.0, 0.0)

    def towards(region, length):
        c = regions[region].mean(axis=0) - pose.xy
        u = c / np.linalg.norm(c)
        return _path_chunk([u * length * k / 8 for k in range(1, 9)])

    assert rules.reaches_endpoint(pose, towards(target, 1.5), target, scene.regions)  # heads into it
    assert not rules.reaches_endpoint(pose, towards(other, 1.5), target, scene.regions)
    dist = np.linalg.norm(regions[target].mean(axis=0) - pose.xy)
    assert rules.reaches_endpoint(pose, towards(target, dist), target, scene.regions)  # ends in it
    assert not rules.reaches_endpoint(pose, towards(target, 0.1), target, scene.regions)  # no heading
    assert not rules.reaches_endpoint(
        pose, towards(other, np.linalg.norm(regions[other].mean(axis=0) - pose.xy)), target, scene.regions
    )  # ends at the distractor


def test_forbidden_region_forward_traversal_and_smoothness():
    scene = build_probe("hallway", "train", 0)
    half = scene.regions["ahead"][2][1] + 0.1  # hallway half width
    pose = Pose(1.0, 0.0, 0.0)
    straight = unicycle_chunk(0.4, 0.0)
    assert not rules.collides(rules.world_polyline(pose, straight), scene.forbidden)
    into_wall = _path_chunk([[0.2 * k, half * k / 4] for k in range(1, 9)])
    assert rules.collides(rules.world_polyline(pose, into_wall), scene.forbidden)
    assert rules.forward_traversal(straight, "straight", 0.5)
    assert not rules.forward_traversal(straight, "left", 0.5)
    assert not rules.forward_traversal(unicycle_chunk(0.05, 0.0), "straight", 0.5)  # 0.2 m only
    assert rules.smoothness(straight) == pytest.approx(1.0)
    zigzag = _path_chunk([[0.25 * k, 0.25 * (-1) ** k] for k in range(1, 9)])
    assert rules.smoothness(zigzag) < 0.2
    assert 0.5 < rules.smoothness(unicycle_chunk(0.25, 30.0)) < 1.0
