"""Trivial baselines of the fixed-instruction probes, scored with the probes' own rules.

A probe rate means little without what an agent that ignores the instruction gets on the same
pairs, and without a check that the rule can be met at all. For every probe item this module
scores geometric chunks that need no policy and no rendering:

* instruction-blind: ``straight`` (straight ahead), ``left`` / ``right`` (a straight line 45 degrees
  to that side) on every family, and on the object families (``object_grounding``,
  ``object_located``) ``random_object`` (a straight line at
  each object in the room in turn: the rate of picking an object at random);
* ``side_word_line`` on ``object_located``: a straight line at the bearing of the instruction's
  side word (0 for "ahead", +-``side_bearing_deg`` for "on the left / right"): it follows the words
  and is blind to the frame, so it says how much of that family the words alone can meet;
* ``aim_at_target`` on the object families: a straight line at the named object's endpoint region
  (an oracle: how much of the rule a chunk that knows the target can meet).

Every chunk moves at the robot's top speed (``max_speed * waypoint_dt`` per step) with a constant
heading, in the chunk convention of :mod:`aqf.data.chunks`.
"""

from __future__ import annotations

import numpy as np

from aqf.data.semantics import MotionThresholds
from aqf.eval.configuration_eval import ProbeConfig
from aqf.eval.metrics import rate
from aqf.eval.probes import OBJECT_FAMILIES, score_sample, target_object, target_side
from aqf.sim.configuration_sim import CameraConfig
from aqf.sim.robot import world_to_local

BLIND = ("straight", "left", "right", "random_object")
WORDS_ONLY = ("side_word_line",)
ORACLE = ("aim_at_target",)
SIDE_ANGLE = np.pi / 4


def side_word_bearing_deg(straight_deg: float, hfov_deg: float) -> float:
    """The bearing of ``side_word_line``: midway between the "ahead" band's edge and the edge of the
    camera's view, where a target named "on the left / right" can be."""
    return (float(straight_deg) + float(hfov_deg) / 2) / 2


# the default: the labeler's 15-degree "ahead" band and the 79-degree camera (27.25 degrees)
SIDE_WORD_BEARING_DEG = side_word_bearing_deg(MotionThresholds().straight_deg, CameraConfig().hfov_deg)


def line_chunk(bearing: float, horizon: int, step_m: float) -> np.ndarray:
    """(H, 4) chunk: ``horizon`` steps of ``step_m`` metres along ``bearing`` (radians, left > 0),
    heading turned to the bearing from the first step on."""
    if horizon < 1 or step_m <= 0:
        raise ValueError(f"need horizon >= 1 and step_m > 0, got {horizon}, {step_m}")
    k = np.arange(1, horizon + 1, dtype=np.float64)[:, None]
    c, s = np.cos(bearing), np.sin(bearing)
    return np.concatenate([k * step_m * np.array([[c, s]]), np.tile([[c, s]], (horizon, 1))], axis=1)


def region_bearing(item, region) -> float:
    """Bearing (rad, counter-clockwise from the robot's heading) of a region's centre in a probe
    item's robot frame; ``region`` is the (N, 2) outline of a probe scene's ``regions``."""
    x, y = world_to_local(item.pose, np.asarray(region, dtype=np.float64).mean(axis=0)[None])[0]
    return float(np.arctan2(y, x))


def baseline_chunks(
    item, horizon: int, step_m: float, motion=None, side_bearing_deg: float = SIDE_WORD_BEARING_DEG
) -> dict[str, list[np.ndarray]]:
    """Each baseline's chunks for one probe item (several for ``random_object``: one per object;
    ``motion``: the thresholds that name the target's side on ``object_located``)."""
    out = {
        "straight": [line_chunk(0.0, horizon, step_m)],
        "left": [line_chunk(SIDE_ANGLE, horizon, step_m)],
        "right": [line_chunk(-SIDE_ANGLE, horizon, step_m)],
    }
    if item.family in OBJECT_FAMILIES:
        regions = item.scene.regions
        objects = [k for k in regions if k.startswith("endpoint_")]
        out["random_object"] = [line_chunk(region_bearing(item, regions[k]), horizon, step_m) for k in objects]
        out["aim_at_target"] = [line_chunk(region_bearing(item, regions[item.target]), horizon, step_m)]
    if item.family == "object_located":
        sign = {"left": 1.0, "straight": 0.0, "right": -1.0}[target_side(item.pose, target_object(item), motion)]
        out["side_word_line"] = [line_chunk(sign * np.deg2rad(side_bearing_deg), horizon, step_m)]
    return out


def probe_baselines(
    items: list,
    pcfg: ProbeConfig,
    motion=None,
    horizon: int = 8,
    step_m: float = 0.25,
    side_bearing_deg: float = SIDE_WORD_BEARING_DEG,
) -> dict:
    """``{family: {"rates": {baseline: Rate dict}, "rates_collision_free": {...}, "best_blind": name,
    "best_blind_collision_free": name}}`` over ``items`` (``rates_collision_free``: correct and
    entering no forbidden region, the probes' strict score)
    (:func:`aqf.eval.probes.probe_items`), each chunk scored by :func:`aqf.eval.probes.score_sample`;
    ``best_blind`` names the best instruction-blind baseline (``motion``: the direction thresholds;
    ``step_m``: metres per chunk step; ``side_bearing_deg``: ``side_word_line``'s bearing)."""
    hits: dict[str, dict[str, list[tuple[bool, bool]]]] = {}
    for it in items:
        fam = hits.setdefault(it.family, {})
        for name, chunks in baseline_chunks(it, horizon, step_m, motion, side_bearing_deg).items():
            scores = [score_sample(it, c, pcfg, motion) for c in chunks]
            fam.setdefault(name, []).extend((s["correct"], s["correct"] and not s["collision"]) for s in scores)
    out: dict = {}
    for fam, by_name in hits.items():
        rates = {n: rate(sum(c for c, _ in v), len(v)).as_dict() for n, v in by_name.items()}
        free = {n: rate(sum(f for _, f in v), len(v)).as_dict() for n, v in by_name.items()}
        blind = [n for n in BLIND if n in rates]
        out[fam] = {
            "rates": rates,
            "rates_collision_free": free,
            "best_blind": max(blind, key=lambda n: rates[n]["value"]),
            "best_blind_collision_free": max(blind, key=lambda n: free[n]["value"]),
        }
    return out


__all__ = ["BLIND", "WORDS_ONLY", "ORACLE", "line_chunk", "baseline_chunks", "probe_baselines", "side_word_bearing_deg"]
