"""Scoring rules of the fixed-instruction probes (paper Supplement B.1), as pure functions of one
sampled trajectory (H, 4) in the local frame of the view pose and the probe scene's regions.

* **directional control** (``bifurcation``): the trajectory *commits to the intended side* when it
  enters that side's branch region, or when its direction (the shared trajectory-interpretation
  rules, :func:`aqf.data.semantics.motion_semantics`) is that side — and it never enters the
  opposite branch. (A 4 s chunk from the stem rarely reaches a branch, so the direction counts.)
* **object grounding** (``object_grounding``): the trajectory ends in the target's endpoint region,
  or it *heads into it*: the ray from the view pose through the final waypoint (at least
  ``MIN_HEADING_M`` away), extended to ``ray_length`` metres, enters the target's region, and the
  target's region centre is angularly the nearest of all endpoint-region centres to that heading
  (passing in front of a nearer object on the way is fine; aiming between two is not); in both
  cases it must not end in another object's region.
* **motion templates** (``hallway``): a template-compatible forward traversal — the trajectory's
  direction is the template's (straight for ``move forward`` / ``follow the hallway``, the side
  for ``veer slightly``) and it advances at least ``min_forward`` metres.
* **collision**: any point of the trajectory (densified every 2 cm, the view pose included) lies in
  one of the scene's forbidden polygons (walls and objects grown by the robot radius).
* **quality** (smoothness) in [0, 1]: ``1 - min(1, mean_k ||p[k+1] - 2 p[k] + p[k-1]|| / 0.25 m)``
  over the positions with the view pose as p[0]: 1 for constant-velocity motion, 0 when the mean
  second difference reaches one full step at top speed (0.25 m per 0.5 s).
"""

from __future__ import annotations

import numpy as np

from aqf.data.semantics import MotionThresholds, motion_semantics
from aqf.sim.geometry import densify_polyline, point_in_polygon
from aqf.sim.robot import Pose, local_to_world

MIN_HEADING_M = 0.3
SMOOTHNESS_SCALE_M = 0.25


def world_polyline(pose: Pose, trajectory: np.ndarray) -> np.ndarray:
    """(H + 1, 2) world positions: the view pose, then the trajectory's waypoints."""
    traj = np.asarray(trajectory, dtype=np.float64)
    return np.vstack([pose.xy[None], local_to_world(pose, traj[:, :2])])


def enters(polyline: np.ndarray, polygon, step: float = 0.02) -> bool:
    """Whether a world polyline passes through ``polygon`` (densified every ``step`` metres)."""
    return bool(point_in_polygon(densify_polyline(polyline, step), np.asarray(polygon)).any())


def collides(polyline: np.ndarray, forbidden: list) -> bool:
    dense = densify_polyline(polyline, 0.02)
    return any(bool(point_in_polygon(dense, np.asarray(poly)).any()) for poly in forbidden)


def commits_to_side(
    pose: Pose, trajectory: np.ndarray, side: str, regions: dict, th: MotionThresholds | None = None
) -> bool:
    """Directional-control correctness (see the module docstring)."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be left or right, got {side!r}")
    other = "right" if side == "left" else "left"
    poly = world_polyline(pose, trajectory)
    if enters(poly, regions[f"{other}_branch"]):
        return False
    return enters(poly, regions[f"{side}_branch"]) or motion_semantics(trajectory, None, th).direction == side


def _ray_entry(origin: np.ndarray, direction: np.ndarray, polygon, length: float, step: float = 0.02) -> float:
    """Distance along the ray at which it first enters ``polygon`` (inf if it does not)."""
    s = np.arange(0.0, length + step, step)
    pts = origin[None] + s[:, None] * direction[None]
    inside = point_in_polygon(pts, np.asarray(polygon))
    return float(s[np.argmax(inside)]) if inside.any() else float("inf")


def reaches_endpoint(pose: Pose, trajectory: np.ndarray, target: str, regions: dict, ray_length: float = 12.0) -> bool:
    """Object-grounding correctness; ``target`` names the target's region (``endpoint_*``)."""
    poly = world_polyline(pose, trajectory)
    end = poly[-1]
    others = [k for k in regions if k.startswith("endpoint_") and k != target]
    if any(point_in_polygon(end[None], np.asarray(regions[k]))[0] for k in others):
        return False
    if point_in_polygon(end[None], np.asarray(regions[target]))[0]:
        return True
    d = end - pose.xy
    dist = float(np.linalg.norm(d))
    if dist < MIN_HEADING_M:
        return False
    u = d / dist
    if not np.isfinite(_ray_entry(pose.xy, u, regions[target], ray_length)):
        return False

    def off_heading(region) -> float:
        c = np.asarray(region, dtype=np.float64).mean(axis=0) - pose.xy
        return abs(float(np.arctan2(u[0] * c[1] - u[1] * c[0], u @ c)))

    return all(off_heading(regions[target]) <= off_heading(regions[k]) for k in others)


def forward_traversal(
    trajectory: np.ndarray, expected_direction: str, min_forward: float = 0.5, th: MotionThresholds | None = None
) -> bool:
    """Motion-template correctness: the expected direction and at least ``min_forward`` m ahead."""
    m = motion_semantics(trajectory, None, th)
    return m.direction == expected_direction and m.features.end_x >= min_forward


def smoothness(trajectory: np.ndarray) -> float:
    """Quality score in [0, 1] (see the module docstring)."""
    p = np.vstack([[0.0, 0.0], np.asarray(trajectory, dtype=np.float64)[:, :2]])
    if len(p) < 3:
        return 1.0
    second = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1)
    return float(1.0 - min(1.0, second.mean() / SMOOTHNESS_SCALE_M))
