"""How much of a dataset's labels the frame can explain.

For every row: is an instance of the goal category visible in the frame (the row's
``visible_objects``, which hold objects of at least ``labeler.min_pixel_frac`` of the frame), and on
which side (the largest visible instance's bearing, through :func:`bearing_direction`)? The
*agreement* of the label with that evidence is the share of goal-visible rows whose label direction
(left / right / straight) equals the goal's side. The dataset card reports both per split, and the
direction shares with the majority direction (the baseline of the backbone's direction accuracy).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from aqf.data.semantics import DIRECTIONS, MotionThresholds, bearing_direction

LATERAL = ("left", "right", "straight")


def goal_side(visible: list[dict], category: str, th: MotionThresholds | None = None) -> str | None:
    """Side of the largest visible instance of ``category`` (None when none is visible)."""
    goal = [v for v in visible if v["category"] == category]
    if not goal:
        return None
    return bearing_direction(max(goal, key=lambda v: v["pixels"])["bearing"], th)


def evidence_stats(rows, th: MotionThresholds | None = None) -> dict:
    """Goal-visible share, label/evidence agreement and direction shares of ``rows`` (a table or a
    list of dicts with ``visible_objects``, ``object_category`` and ``direction``)."""
    if hasattr(rows, "select_columns"):  # a datasets table: decode the three columns once
        rows = rows.select_columns(["visible_objects", "object_category", "direction"])
    cols = list(rows)
    n = visible = lateral = agree = 0
    directions: Counter = Counter()
    for r in cols:
        n += 1
        directions[r["direction"]] += 1
        side = goal_side(r["visible_objects"], r["object_category"], th)
        if side is None:
            continue
        visible += 1
        if r["direction"] in LATERAL and side in LATERAL:
            lateral += 1
            agree += int(r["direction"] == side)
    majority = directions.most_common(1)[0] if directions else ("none", 0)
    rule = perception_rule(cols, th)
    return {
        "rows": n,
        "goal_visible_share": visible / max(1, n),
        "perception_rule_accuracy": rule["accuracy"],
        "perception_rule_default": rule["default"],
        "goal_visible_rows": visible,
        "lateral_goal_visible_rows": lateral,
        "label_evidence_agreement": agree / lateral if lateral else float("nan"),
        "direction_shares": {k: v / max(1, n) for k, v in sorted(directions.items())},
        "majority_direction": majority[0],
        "majority_direction_share": majority[1] / max(1, n),
    }


STOP_NEAR_M = 1.5  # perception rule: a visible goal this near (footprint distance) means stop
EVIDENCE_GROUPS = ("goal not visible", "goal visible", "goal near")


def goal_evidence(row: dict, th: MotionThresholds | None = None) -> tuple[str, str | None]:
    """What a perfect perceiver of the goal sees in a row's frame: its group in ``EVIDENCE_GROUPS``
    and the direction it implies (``stop`` when near, the goal's side when visible, None when the
    goal is not in view)."""
    goal = [v for v in row["visible_objects"] if v["category"] == row["object_category"]]
    if not goal:
        return EVIDENCE_GROUPS[0], None
    if min(v["distance"] for v in goal) <= STOP_NEAR_M:
        return EVIDENCE_GROUPS[2], "stop"
    return EVIDENCE_GROUPS[1], goal_side(goal, row["object_category"], th)


def perception_rule(rows, th: MotionThresholds | None = None) -> dict:
    """How much of the label directions a perfect perceiver of the goal could get from the frame alone:
    a visible goal within ``STOP_NEAR_M`` -> stop, a visible goal -> its side, no goal in view -> the
    most common direction of such rows (fitted on ``rows``). A diagnostic of the labels, not of a model:
    a backbone that only reads the goal from the image tops out near it. ``predictions``: the rule's
    direction per row, ``groups``: each row's evidence group."""
    rows = list(rows)
    evidence = [goal_evidence(r, th) for r in rows]
    blind = Counter(r["direction"] for r, (_, side) in zip(rows, evidence) if side is None)
    default = blind.most_common(1)[0][0] if blind else "straight"
    predictions = [default if side is None else side for _, side in evidence]
    hits = sum(int(p == r["direction"]) for p, r in zip(predictions, rows))
    return {
        "accuracy": hits / max(1, len(rows)),
        "default": default,
        "predictions": predictions,
        "groups": [g for g, _ in evidence],
    }


def accuracy_by_goal_evidence(rows, predicted: list[str | None], th: MotionThresholds | None = None) -> dict:
    """Direction accuracy of ``predicted`` (one direction or None per row) within each evidence group
    of ``rows``, beside the perception rule's accuracy and the group's majority direction there: where
    a model falls short of a perfect perceiver (the goal's side, the stop call, the blind guess)."""
    rows = list(rows)
    rule = perception_rule(rows, th)
    out = {}
    for group in EVIDENCE_GROUPS:
        idx = [i for i, g in enumerate(rule["groups"]) if g == group]
        if not idx:
            continue
        labels = Counter(rows[i]["direction"] for i in idx)
        majority, m = labels.most_common(1)[0]
        out[group] = {
            "rows": len(idx),
            "direction_accuracy": sum(predicted[i] == rows[i]["direction"] for i in idx) / len(idx),
            "perception_rule_accuracy": sum(rule["predictions"][i] == rows[i]["direction"] for i in idx) / len(idx),
            "majority_direction": majority,
            "majority_direction_baseline": m / len(idx),
        }
    return out


def format_share(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{100 * x:.1f}%"


def row_context(visible: list[dict], th: MotionThresholds | None = None):
    """A :class:`~aqf.data.grammar.DirectionContext` from a row's visible objects, for resolving the
    direction of an object template generated for that row's frame: every visible object by its
    bearing, every visible door also as a doorway, and a pathway along the heading (a row does not
    store the room's axis; the labeler names a pathway only when the axis is within 25 degrees of
    the heading, i.e. straight)."""
    from aqf.data.grammar import DirectionContext, Landmark

    lms = []
    for v in visible:
        lms.append(
            Landmark(
                "object",
                v["category"],
                float(v["bearing"]),
                float(v["distance"]),
                v.get("color"),
                int(v.get("object_id", -1)),
            )
        )
        if v["category"] == "door":
            lms.append(
                Landmark(
                    "doorway",
                    "door",
                    float(v["bearing"]),
                    float(v["distance"]),
                    v.get("color"),
                    int(v.get("object_id", -1)),
                )
            )
    lms.append(Landmark("pathway", None, 0.0, 0.0))
    return DirectionContext(lms, th or MotionThresholds())


def direction_scores(label_dirs: list[str], predicted: list[str | None], ood: list[bool]) -> dict:
    """Direction accuracy of generated instructions against their labels, with the majority-direction
    baseline (always answering the most common label direction of these rows), the OOD rate, the
    share whose direction could not be resolved, and the confusion matrix (label -> predicted; an
    unresolved or OOD prediction is ``none``)."""
    n = len(label_dirs)
    counts = Counter(label_dirs)
    majority, m = counts.most_common(1)[0] if counts else ("none", 0)
    confusion = {d: {p: 0 for p in DIRECTIONS + ("none",)} for d in sorted(set(label_dirs) | set(DIRECTIONS))}
    hits = 0
    for want, got in zip(label_dirs, predicted):
        confusion[want][got if got in DIRECTIONS else "none"] += 1
        hits += int(got is not None and got == want)
    return {
        "rows": n,
        "direction_accuracy": hits / max(1, n),
        "majority_direction_baseline": m / max(1, n),
        "majority_direction": majority,
        "ood_rate": sum(ood) / max(1, n),
        "unresolved_rate": sum(p is None for p in predicted) / max(1, n),
        "per_direction_accuracy": {d: confusion[d][d] / max(1, counts[d]) for d in sorted(counts)},
        "confusion": confusion,
    }


def name_the_goal_baseline(rows) -> float:
    """Direction accuracy of an image-blind answer that reads only the task: always "move towards
    the {goal}", its direction resolved through the row's visible objects (unresolved, hence wrong,
    when the goal is not in view). Because object templates take their direction from the frame, this
    text-only answer is the baseline a backbone must beat to show it reads the image."""
    from aqf.data.grammar import Instruction, direction, object_target

    hits = n = 0
    for r in rows:
        n += 1
        instr = Instruction("move_towards", None, object_target(r["object_category"]))
        hits += int(direction(instr, row_context(r["visible_objects"])) == r["direction"])
    return hits / max(1, n)
