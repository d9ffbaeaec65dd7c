"""What the current frame shows and what the future path does relative to it: visible objects
from the segmentation image, and the four landmark relations the object templates describe
(approaching the goal, passing through a doorway, following a pathway, bending around an obstacle).

All functions are pure: a scene, the current world pose, the chunk's future world positions and the
segmentation image in, plain data out.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from aqf.data.grammar import Landmark
from aqf.sim.geometry import densify_polyline
from aqf.sim.robot import Pose, world_to_local
from aqf.sim.scene import Doorway, Room, SceneSpec


@dataclass(frozen=True)
class VisibleObject:
    """A scene object seen in the frame. ``box`` = (x0, y0, x1, y1) pixels, inclusive;
    ``distance``: metres from the robot centre to the object's footprint; ``bearing``: radians of
    the object centre in the local frame (left positive)."""

    object_id: int
    category: str
    color: str
    box: tuple[int, int, int, int]
    pixels: int
    distance: float
    bearing: float

    def as_dict(self) -> dict:
        d = asdict(self)
        d["box"] = list(self.box)
        return d


def visible_objects(
    seg: np.ndarray, scene: SceneSpec, pose: Pose, min_pixels: int = 1, scale: int = 1
) -> list[VisibleObject]:
    """Objects with at least ``min_pixels`` pixels in the segmentation ``seg`` (H, W), sorted by id.

    ``scale``: how much smaller ``seg`` is than the frame; boxes and pixel counts are reported in
    frame pixels (``min_pixels`` too)."""
    flat = seg.ravel()
    ids, counts = np.unique(flat[flat >= 0], return_counts=True)
    if len(ids) == 0:
        return []
    fp = scene.footprints()
    owners = fp.owners()
    shape_d = fp.shape_distances(pose.xy[None])[0]
    out = []
    W = seg.shape[1]
    for oid, n in zip(ids.tolist(), counts.tolist()):
        n *= scale * scale
        if n < min_pixels or oid >= len(scene.objects):
            continue
        rows, cols = np.divmod(np.flatnonzero(flat == oid), W)
        obj = scene.objects[oid]
        local = world_to_local(pose, np.asarray(obj.center)[None])[0]
        sel = owners == oid
        dist = float(shape_d[sel].min()) if sel.any() else float(np.hypot(*local))
        out.append(
            VisibleObject(
                int(oid),
                obj.category,
                obj.color,
                (
                    int(cols.min()) * scale,
                    int(rows.min()) * scale,
                    int(cols.max() + 1) * scale - 1,
                    int(rows.max() + 1) * scale - 1,
                ),
                int(n),
                max(0.0, dist),
                float(np.arctan2(local[1], local[0])),
            )
        )
    return out


def _local_bearing(pose: Pose, xy) -> tuple[float, float]:
    p = world_to_local(pose, np.asarray(xy, dtype=np.float64)[None])[0]
    return float(np.arctan2(p[1], p[0])), float(np.hypot(p[0], p[1]))


def door_of(scene: SceneSpec, object_id: int) -> Doorway | None:
    for d in scene.doors:
        if d.object_index == object_id:
            return d
    return None


def pathway_rooms(scene: SceneSpec, max_width: float = 2.2, min_aspect: float = 2.0) -> list[Room]:
    """Rooms that read as a pathway: corridors, and any room long and narrow enough."""
    out = []
    for r in scene.rooms:
        w, h = r.hi[0] - r.lo[0], r.hi[1] - r.lo[1]
        if r.kind == "corridor" or (min(w, h) <= max_width and max(w, h) >= min_aspect * min(w, h)):
            out.append(r)
    return out


def _axis_bearing(room: Room, pose: Pose) -> float:
    """Bearing of the room's long axis, in whichever of its two directions is closer to the heading."""
    w, h = room.hi[0] - room.lo[0], room.hi[1] - room.lo[1]
    axis = 0.0 if w >= h else np.pi / 2
    rel = np.angle(np.exp(1j * (axis - pose.yaw)))
    if abs(rel) > np.pi / 2:
        rel = np.angle(np.exp(1j * (rel + np.pi)))
    return float(rel)


def view_landmarks(scene: SceneSpec, pose: Pose, visible: list[VisibleObject]) -> list[Landmark]:
    """Landmarks the object templates can refer to from ``pose``: every visible object, every visible
    doorway (as kind ``doorway``) and the pathway the robot stands in, if any."""
    out = []
    for v in visible:
        out.append(Landmark("object", v.category, v.bearing, v.distance, v.color, v.object_id))
        door = door_of(scene, v.object_id)
        if door is not None:
            b, d = _local_bearing(pose, door.center)
            out.append(Landmark("doorway", "door", b, d, v.color, v.object_id))
    for room in pathway_rooms(scene):
        if room.contains(pose.xy):
            out.append(Landmark("pathway", None, _axis_bearing(room, pose), 0.0))
    return out


# ----------------------------------------------------------------------------- path relations
def _segments_cross(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    def orient(u, v, w):
        return (v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0])

    d1, d2 = orient(a, b, p), orient(a, b, q)
    d3, d4 = orient(p, q, a), orient(p, q, b)
    return d1 * d2 < 0 and d3 * d4 < 0


def doorway_passed(
    scene: SceneSpec, path_xy: np.ndarray, visible: list[VisibleObject], near_field: float
) -> VisibleObject | None:
    """The visible door whose opening the path (world polyline, current position first) crosses."""
    for v in visible:
        door = door_of(scene, v.object_id)
        if door is None or v.distance > near_field:
            continue
        c = np.asarray(door.center)
        t = np.array([1.0, 0.0]) if door.axis == "x" else np.array([0.0, 1.0])
        a, b = c - t * door.width / 2, c + t * door.width / 2
        for i in range(len(path_xy) - 1):
            if _segments_cross(path_xy[i], path_xy[i + 1], a, b):
                return v
    return None


def pathway_followed(
    scene: SceneSpec, pose: Pose, path_xy: np.ndarray, min_length: float = 1.0, max_angle_deg: float = 25.0
) -> float | None:
    """Axis bearing of the pathway the path runs along (start and end inside it, displacement of at
    least ``min_length`` aligned with its axis, heading aligned too), else None."""
    end = path_xy[-1]
    disp = end - pose.xy
    if float(np.linalg.norm(disp)) < min_length:
        return None
    for room in pathway_rooms(scene):
        if not (room.contains(pose.xy) and room.contains(end)):
            continue
        axis = _axis_bearing(room, pose)
        move = float(np.angle(np.exp(1j * (np.arctan2(disp[1], disp[0]) - pose.yaw))))
        if abs(np.rad2deg(axis)) <= max_angle_deg and abs(np.rad2deg(move - axis)) <= max_angle_deg:
            return axis
    return None


def obstacle_bypassed(
    scene: SceneSpec,
    pose: Pose,
    path_xy: np.ndarray,
    visible: list[VisibleObject],
    robot_radius: float,
    exclude_category: str | None = None,
    pass_within: float = 0.8,
    block_margin: float = 0.05,
    min_deviation: float = 0.15,
    min_length: float = 1.0,
) -> VisibleObject | None:
    """A visible object ahead that is in the way — it blocks the straight line to the chunk's end,
    or the line along the current heading over the chunk's length — while the path bends around it:
    it swerves at least ``min_deviation`` metres sideways, away from the object (relative to the
    current heading), and passes within ``pass_within`` metres of its footprint."""
    end = path_xy[-1]
    length = float(np.linalg.norm(np.diff(path_xy, axis=0), axis=1).sum())
    if float(np.linalg.norm(end - pose.xy)) < min_length:
        return None
    fp = scene.footprints()
    owner = None
    ahead = pose.xy + min(length, 2.5) * np.array([np.cos(pose.yaw), np.sin(pose.yaw)])
    for target in (end, ahead):
        t, hit = fp.sweep(pose.xy, target, robot_radius + block_margin)
        if t < 1.0 and hit is not None and hit >= 0:
            owner = hit
            break
    if owner is None:
        return None
    for v in visible:
        if v.object_id != owner or v.category in ("door", exclude_category):
            continue
        local = world_to_local(pose, np.asarray(scene.objects[owner].center)[None])[0]
        if not (0.2 <= local[0] <= 2.5 and abs(np.rad2deg(v.bearing)) <= 45.0):
            return None
        lat = world_to_local(pose, path_xy)[:, 1]
        swerve = float(np.max(-np.sign(local[1]) * lat)) if abs(local[1]) > 0.05 else float(np.max(np.abs(lat)))
        if swerve < min_deviation:
            return None
        dense = densify_polyline(path_xy, 0.05)
        d = fp.shape_distances(dense)[:, fp.owners() == owner]
        if d.size and float(d.min()) <= pass_within:
            return v
    return None


def goal_approached(
    pose: Pose,
    path_xy: np.ndarray,
    visible: list[VisibleObject],
    category: str,
    scene: SceneSpec,
    near_field: float,
    min_gain: float = 0.25,
) -> list[VisibleObject]:
    """Visible near-field instances of the goal category that the path gets at least ``min_gain``
    metres closer to (nearest first)."""
    fp = scene.footprints()
    owners = fp.owners()
    end_d = fp.shape_distances(path_xy[-1][None])[0]
    out = []
    for v in visible:
        if v.category != category or v.distance > near_field or abs(np.rad2deg(v.bearing)) > 50.0:
            continue
        sel = owners == v.object_id
        if sel.any() and v.distance - float(end_d[sel].min()) >= min_gain:
            out.append(v)
    return sorted(out, key=lambda v: v.distance)
