"""The expert: plans a clearance-keeping path to the nearest goal view point and follows it with
pure pursuit under the robot's limits, turns to face the goal object, then calls stop."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqf.sim.geometry import clamp, wrap_angle
from aqf.sim.navmesh import PlannedPath
from aqf.sim.robot import Pose
from aqf.sim.world import World, spl


@dataclass
class ExpertRollout:
    poses: np.ndarray  # (T, 3) world (x, y, yaw) at every sim step, start included
    path: PlannedPath
    collisions: int
    called_stop: bool
    success: bool
    spl: float
    distance_to_goal: float
    path_length: float
    goal_object: int


CORNER_RADIUS = 0.1  # m: how early the expert starts turning around a path vertex
TURN_IN_PLACE_DEG = 30.0  # heading errors above this are turned away before driving


def _lookahead_point(path: np.ndarray, cum: np.ndarray, xy: np.ndarray, lookahead: float, s_min: float):
    """Point ``lookahead`` metres ahead of the projection of ``xy`` on the polyline (not behind s_min)."""
    a, seg = path[:-1], np.diff(path, axis=0)
    L2 = np.einsum("ij,ij->i", seg, seg)
    ok = (L2 > 1e-18) & (cum[1:] >= s_min)
    best_s = s_min
    if ok.any():
        u = np.clip(np.einsum("ij,ij->i", xy[None] - a, seg) / np.where(ok, L2, 1.0), 0.0, 1.0)
        s_all = cum[:-1] + u * np.sqrt(L2)
        d_all = np.linalg.norm(a + u[:, None] * seg - xy[None], axis=1)
        ok &= s_all >= s_min - 1e-9
        if ok.any():
            k = int(np.flatnonzero(ok)[np.argmin(d_all[ok])])  # first of equally near segments, as before
            best_s = float(s_all[k])
    # Do not look past the next vertex until within CORNER_RADIUS of it: string-pulled segments are
    # clear with half the planner's clearance, and cutting a corner by more than that could touch.
    nxt = int(np.searchsorted(cum, best_s + 1e-9, side="right"))
    nxt = min(nxt, len(cum) - 1)
    if cum[nxt] - best_s > CORNER_RADIUS or nxt == len(cum) - 1:
        cap = cum[nxt]
    else:
        cap = cum[min(nxt + 1, len(cum) - 1)]
    s_target = min(best_s + lookahead, cap)
    k = int(np.searchsorted(cum, s_target, side="right") - 1)
    k = min(max(k, 0), len(path) - 2)
    L = cum[k + 1] - cum[k]
    u = 0.0 if L < 1e-9 else (s_target - cum[k]) / L
    return path[k] + u * (path[k + 1] - path[k]), best_s


def run_expert(world: World, start: Pose, category: str, max_time: float = 300.0) -> ExpertRollout:
    """Drives from ``start`` to the nearest ``category`` goal; deterministic given the scene."""
    cfg = world.cfg
    plan = world.plan_to_goal(start.xy, category)
    robot = world.make_robot(start)
    path = plan.points
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    dt = cfg.robot.sim_dt
    max_w = np.deg2rad(cfg.robot.max_turn_rate_deg)
    poses = [robot.pose.as_array()]
    s_prog = 0.0
    goal_obj = world.closest_goal_object(category, path[-1])
    face = np.asarray(world.scene.objects[goal_obj].center) if goal_obj is not None else path[-1]
    # already at a goal view point: only turn to face the object (driving a few centimetres to the
    # path's end cell would need a turn there and back, a motion the labeler would call a turn)
    at_goal = world.distance_to_goal(category, start.xy) <= 0.5 * cfg.episode.success_distance
    phase = "face" if at_goal else "drive"
    called_stop = False
    for _ in range(int(max_time / dt)):
        xy = robot.pose.xy
        if phase == "drive":
            to_end = float(np.linalg.norm(path[-1] - xy))
            if to_end <= 0.04 and s_prog >= cum[-1] - cfg.planner.lookahead:
                phase = "face"
                continue
            target, s_prog = _lookahead_point(path, cum, xy, cfg.planner.lookahead, s_prog)
            delta = target - xy
            err = wrap_angle(np.arctan2(delta[1], delta[0]) - robot.pose.yaw)
            if abs(err) > np.deg2rad(TURN_IN_PLACE_DEG):
                v, w = 0.0, clamp(float(err) / dt, max_w)
            else:
                v = min(cfg.robot.max_speed, to_end / dt) * max(0.0, np.cos(err)) ** 2
                w = clamp(cfg.controller.heading_gain * float(err), max_w)
        else:
            delta = face - xy
            err = wrap_angle(np.arctan2(delta[1], delta[0]) - robot.pose.yaw)
            if abs(err) < np.deg2rad(2.0):
                called_stop = True
                break
            v, w = 0.0, clamp(float(err) / dt, max_w)
        robot.step(float(v), float(w))
        poses.append(robot.pose.as_array())
    d_goal = world.distance_to_goal(category, robot.pose.xy)
    shortest = world.distance_to_goal(category, start.xy)
    success = called_stop and d_goal <= cfg.episode.success_distance
    return ExpertRollout(
        poses=np.asarray(poses),
        path=plan,
        collisions=robot.collisions,
        called_stop=called_stop,
        success=success,
        spl=spl(success, shortest, robot.path_length),
        distance_to_goal=d_goal,
        path_length=robot.path_length,
        goal_object=-1 if goal_obj is None else goal_obj,
    )
