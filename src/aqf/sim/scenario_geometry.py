"""The defining geometry of the paper's four short closed-loop scenarios (its Figure "Four closed-loop
real-scene test scenarios"), as candidate tests on one world. Each ``candidate_*`` function draws one
start for a goal ``category`` from ``rng`` and returns ``(start_xy, yaw, extra)`` or None after
recording why it rejected the draw in ``stats`` (a :class:`~aqf.sim.scenarios.GenerationStats`).

* :func:`candidate_far_visible` (``fridge_far_target``): the target visible at the start, 4-8 m away
  (straight line to its centre), its centre projected into the outer 25% of the image width.
* :func:`candidate_turn_around` (``chair_turn_around``): the target behind the start or barely
  visible (at most ``BARELY_VISIBLE_FRAC`` of the pixels), a salient distractor object ahead.
* :func:`candidate_sharp_turn` (``table_sharp_turn``): the target out of sight around a corner
  (the planned path turns more than 70 degrees within its first 3 m) behind a doorway into a room
  restyled with the other visual domain's floor, walls and lighting (an abrupt visual transition).

The episode lengths follow the paper's raw counts (about 3-9 control steps per episode).
Visibility is read from the segmentation render at ``SEG_DOWNSCALE``, as the labeler reads it.
"""

from __future__ import annotations

import numpy as np

from aqf.errors import UnreachableGoalError
from aqf.sim.geometry import wrap_angle

FAR_RANGE_M = (4.0, 8.0)
EDGE_SHARE = 0.25  # the target's centre lies within this outer share of the image width
VISIBLE_MIN_FRAC = 0.004  # of the frame: counts as visible (the labeler's default)
BARELY_VISIBLE_FRAC = 0.02  # of the frame: "barely visible" upper bound (turn-around)
DISTRACTOR_MIN_FRAC = 0.03  # of the frame: a salient distractor
DISTRACTOR_MAX_BEARING_DEG = 30.0
TURN_AROUND_GEODESIC_M = (1.5, 4.5)
SHORT_SHARP_TURN_DEG, SHORT_SHARP_TURN_WITHIN_M = 70.0, 3.0
SHARP_TURN_MAX_GEODESIC_M = 7.0
SEG_DOWNSCALE = 2


def scene_hfov_deg(world) -> float:
    """The horizontal field of view this scene's camera actually has (domain jitter included)."""
    return float(world.cfg.camera.hfov_deg + world.scene.visual.hfov_offset_deg)


def image_column_fraction(bearing: float, hfov_deg: float) -> float:
    """Where a point at ``bearing`` (radians, left positive) projects, as a fraction of the image
    width from the left edge (a pinhole camera; outside [0, 1] means out of view)."""
    return (
        float(0.5 - 0.5 * np.tan(bearing) / np.tan(np.deg2rad(hfov_deg) / 2))
        if abs(bearing) < np.pi / 2
        else (float("-inf") if bearing > 0 else float("inf"))
    )


def edge_bearing_range(
    hfov_deg: float, edge_share: float = EDGE_SHARE, margin_deg: float = 2.0, inner_deg: float = 5.0
) -> tuple[float, float]:
    """|bearing| range (radians) whose projection lies in the outer ``edge_share`` of the width, kept
    ``margin_deg`` inside that band and ``inner_deg`` inside the image edge."""
    half = np.deg2rad(hfov_deg) / 2
    lo = float(np.arctan((1.0 - 2.0 * edge_share) * np.tan(half))) + np.deg2rad(margin_deg)
    return lo, float(half - np.deg2rad(inner_deg))


def pixel_counts(world, x: float, y: float, yaw: float) -> dict[int, int]:
    """Frame pixels per scene object seen from (x, y, yaw)."""
    seg = world.renderer().segmentation(x, y, yaw, SEG_DOWNSCALE)
    ids, counts = np.unique(seg[seg >= 0], return_counts=True)
    return {int(i): int(c) * SEG_DOWNSCALE * SEG_DOWNSCALE for i, c in zip(ids, counts)}


def frame_pixels(world) -> int:
    return int(world.cfg.camera.width * world.cfg.camera.height)


def bearing_to(start: np.ndarray, yaw: float, target) -> float:
    d = np.asarray(target, dtype=np.float64) - np.asarray(start, dtype=np.float64)
    return float(wrap_angle(np.arctan2(d[1], d[0]) - yaw))


def _reachable_instances(world, stats, category: str) -> list[int]:
    ids = list(world.goals(category).object_ids)
    if not ids:
        stats.reject("no reachable goal instance")
    return ids


def _free_cells(world, category: str) -> np.ndarray:
    return np.nonzero(world.grid.free_plan & np.isfinite(world.goals(category).field))[0]


def _jittered(world, rng, cell: int) -> np.ndarray:
    return world.grid.centers[cell] + rng.uniform(-0.3, 0.3, 2) * world.grid.cell


def _in_sight(world, start: np.ndarray, obj_index: int) -> bool:
    target = np.asarray(world.scene.objects[obj_index].center, dtype=np.float64)
    _, owner = world.footprints.first_hits(start[None], target[None])
    return int(owner[0]) == obj_index


def _valid_start(world, stats, category: str, start: np.ndarray, goal: int) -> bool:
    if not world.grid.is_free(start, plan=True):
        stats.reject("start not free")
        return False
    if world.distance_to_goal(category, start) < world.cfg.episode.min_geodesic:
        stats.reject("start too close")
        return False
    if world.closest_goal_object(category, start) != goal:
        stats.reject("another instance is nearer")
        return False
    return True


def start_at_geodesic(world, rng, stats, category: str, lo: float, hi: float, what: str):
    """(start, goal index) drawn among free cells ``lo``-``hi`` m (geodesic) from the nearest
    ``category`` view point, or None (reason recorded)."""
    if not _reachable_instances(world, stats, category):
        return None
    cells = _free_cells(world, category)
    geo = world.grid.distances_at(world.goals(category).field, world.grid.centers[cells])
    cells = cells[(geo >= lo) & (geo <= hi)]
    if len(cells) == 0:
        stats.reject(f"no free cell at {what} distance")
        return None
    start = _jittered(world, rng, int(cells[int(rng.integers(len(cells)))]))
    goal = world.closest_goal_object(category, start)
    if goal is None or not _valid_start(world, stats, category, start, goal):
        return None
    return start, goal


def planned_path(world, stats, start: np.ndarray, category: str) -> np.ndarray | None:
    """The planner's path to the nearest goal view point, or None (counted as unreachable)."""
    try:
        return world.plan_to_goal(start, category).points
    except UnreachableGoalError:
        stats.unreachable += 1
        stats.reject("goal unreachable")
        return None


def candidate_far_visible(world, rng, stats, category: str):
    """``fridge_far_target``: the target 4-8 m away, visible, its centre in the outer image band."""
    ids = _reachable_instances(world, stats, category)
    if not ids:
        return None
    goal = ids[int(rng.integers(len(ids)))]
    centre = np.asarray(world.scene.objects[goal].center, dtype=np.float64)
    cells = _free_cells(world, category)
    dist = np.linalg.norm(world.grid.centers[cells] - centre[None], axis=1)
    cells = cells[(dist >= FAR_RANGE_M[0] + 0.1) & (dist <= FAR_RANGE_M[1] - 0.1)]
    if len(cells) == 0:
        stats.reject("no free cell 4-8 m from the target")
        return None
    start = _jittered(world, rng, int(cells[int(rng.integers(len(cells)))]))
    if not _valid_start(world, stats, category, start, goal):
        return None
    if not _in_sight(world, start, goal):
        stats.reject("target not in line of sight")
        return None
    hfov = scene_hfov_deg(world)
    lo, hi = edge_bearing_range(hfov)
    side = 1.0 if rng.random() < 0.5 else -1.0
    yaw = float(wrap_angle(np.arctan2(*(centre - start)[::-1]) - side * rng.uniform(lo, hi)))
    frac = image_column_fraction(bearing_to(start, yaw, centre), hfov)
    if not (frac <= EDGE_SHARE or frac >= 1.0 - EDGE_SHARE) or not 0.0 <= frac <= 1.0:
        stats.reject("target centre not near the image edge")
        return None
    if pixel_counts(world, start[0], start[1], yaw).get(goal, 0) < VISIBLE_MIN_FRAC * frame_pixels(world):
        stats.reject("target occluded in the frame")
        return None
    return start, yaw, None


def candidate_turn_around(world, rng, stats, category: str):
    """``chair_turn_around``: the target behind or barely visible, a salient distractor ahead."""
    got = start_at_geodesic(world, rng, stats, category, *TURN_AROUND_GEODESIC_M, "turn-around")
    if got is None:
        return None
    start, goal = got
    away = np.arctan2(*(np.asarray(world.scene.objects[goal].center) - start)[::-1]) + np.pi
    # face a distractor roughly opposite the target: another category's object in front
    others = [
        o
        for o in world.scene.objects
        if o.category not in (category, "door")
        and abs(bearing_to(start, away, o.center)) <= np.deg2rad(50)
        and 0.8 <= float(np.linalg.norm(np.asarray(o.center) - start)) <= 5.0
    ]
    if not others:
        stats.reject("no distractor opposite the target")
        return None
    d = others[int(rng.integers(len(others)))]
    yaw = float(wrap_angle(np.arctan2(*(np.asarray(d.center) - start)[::-1]) + rng.uniform(-0.15, 0.15)))
    px = pixel_counts(world, start[0], start[1], yaw)
    n = frame_pixels(world)
    if sum(px.get(o.index, 0) for o in world.scene.objects_of(category)) > BARELY_VISIBLE_FRAC * n:
        stats.reject("target more than barely visible")
        return None
    salient = [
        o
        for o in world.scene.objects
        if o.category not in (category, "door")
        and px.get(o.index, 0) >= DISTRACTOR_MIN_FRAC * n
        and abs(bearing_to(start, yaw, o.center)) <= np.deg2rad(DISTRACTOR_MAX_BEARING_DEG)
    ]
    if not salient:
        stats.reject("no salient distractor ahead")
        return None
    return start, yaw, None


def max_turn_within(points: np.ndarray, within: float) -> float:
    """Largest heading change (degrees) from the first segment's heading within ``within`` metres."""
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    keep = lengths > 1e-6
    seg, lengths = seg[keep], lengths[keep]
    if len(seg) == 0:
        return 0.0
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    start_s = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    inside = start_s <= within
    return float(np.rad2deg(np.abs(wrap_angle(heading[inside] - heading[0])).max()))


def crossed_doorway(world, points: np.ndarray, room: int):
    """The first doorway into room ``room`` that the polyline crosses (None if it stays out)."""
    from aqf.sim.geometry import densify_polyline

    dense = densify_polyline(points, 0.05)
    inside = np.array([world.scene.rooms[room].contains(p) for p in dense])
    if not inside.any() or inside[0]:
        return None
    k = int(np.argmax(inside))
    for door in world.scene.doors:
        if room in door.rooms and np.linalg.norm(np.asarray(door.center) - dense[k]) <= 0.8:
            return door
    return None


def candidate_sharp_turn(world, rng, stats, category: str):
    """``table_sharp_turn``: the target around a corner (out of sight, the path turns > 70 degrees
    within 3 m) in another room, entered through a doorway; ``extra`` restyles that room."""
    got = start_at_geodesic(world, rng, stats, category, 2.0, SHARP_TURN_MAX_GEODESIC_M, "sharp-turn")
    if got is None:
        return None
    start, goal = got
    obj = world.scene.objects[goal]
    room = world.scene.room_at(start)
    if obj.room < 0 or room is None or room.index == obj.room:
        stats.reject("target in the start room")
        return None
    path = planned_path(world, stats, start, category)
    if path is None:
        return None
    if max_turn_within(path, SHORT_SHARP_TURN_WITHIN_M) <= SHORT_SHARP_TURN_DEG:
        stats.reject("no sharp turn within 3 m")
        return None
    door = crossed_doorway(world, path, obj.room)
    if door is None:
        stats.reject("route enters the target room through no doorway")
        return None
    first = path[min(len(path) - 1, 1)] - path[0]
    yaw = float(np.arctan2(first[1], first[0]))
    px = pixel_counts(world, start[0], start[1], yaw)
    if any(px.get(o.index, 0) > 0 for o in world.scene.objects_of(category)):
        stats.reject("target visible from the start")
        return None
    other = "shifted" if world.scene.domain == "train" else "train"
    edit = {
        "tag": f"restyle{obj.room}-{other}",
        "restyle_room": {
            "room": int(obj.room),
            "domain": other,
            "seed": int(rng.integers(1 << 30)),
            "door": int(door.index),
        },
    }
    return start, yaw, edit
