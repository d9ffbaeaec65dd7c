"""Kinematic robot base and the local-frame trajectory controller.

The robot is a disc (``RobotConfig.radius``) moving as a unicycle: forward speed |v| <= max_speed,
turn rate |w| <= max_turn_rate. Each integration step sweeps the disc exactly against the scene
(:meth:`Footprints.sweep`); a motion that would touch an obstacle stops at contact (2 mm short)
and counts one collision. Turning in place never collides (the footprint is a disc).

Trajectories follow the project convention: K steps of (x, y, yaw_dx, yaw_dy) in the local frame
of the pose where execution starts, x forward, y left, metres; one step per ``waypoint_dt``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aqf.errors import AQFError
from aqf.sim.configuration_sim import ControllerConfig, RobotConfig
from aqf.sim.geometry import Footprints, clamp, wrap_angle

_BACKOFF = 2e-3
_LOCAL_MARGIN = 0.75  # m: slack of the cached nearby-shape box


@dataclass
class Pose:
    x: float
    y: float
    yaw: float

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw])

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])


def local_to_world(origin: Pose, local_xy: np.ndarray) -> np.ndarray:
    """(K, 2) points in the local frame of ``origin`` -> world xy."""
    c, s = np.cos(origin.yaw), np.sin(origin.yaw)
    p = np.asarray(local_xy, dtype=np.float64).reshape(-1, 2)
    return np.stack([origin.x + c * p[:, 0] - s * p[:, 1], origin.y + s * p[:, 0] + c * p[:, 1]], 1)


def world_to_local(origin: Pose, world_xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(origin.yaw), np.sin(origin.yaw)
    d = np.asarray(world_xy, dtype=np.float64).reshape(-1, 2) - np.array([origin.x, origin.y])[None]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)


class Robot:
    """A disc robot in a scene; tracks its pose, travelled path length and collision count."""

    def __init__(self, footprints: Footprints, cfg: RobotConfig, pose: Pose) -> None:
        self.footprints = footprints
        self.cfg = cfg
        self.max_turn = np.deg2rad(cfg.max_turn_rate_deg)
        self.collisions = 0
        self.path_length = 0.0
        self.pose = Pose(pose.x, pose.y, pose.yaw)
        self._local: Footprints | None = None  # shapes near the robot (see _nearby)
        self._local_box = (np.zeros(2), np.zeros(2))
        self._free = (np.zeros(2), -1.0)  # a ball known to be free for the disc centre
        if footprints.disc_collides(self.pose.xy, cfg.radius):
            raise AQFError(f"start pose ({pose.x:.2f}, {pose.y:.2f}) overlaps an obstacle")

    def _nearby(self, p0: np.ndarray, p1: np.ndarray) -> Footprints:
        """Shapes that can touch a disc swept from p0 to p1: the scene's subset intersecting a box
        around the robot, rebuilt when the swept disc's bounds leave it. Exact, because a shape can
        only touch the disc if its bounds meet the disc's bounds, which lie inside the box."""
        r = self.cfg.radius
        lo, hi = np.minimum(p0, p1) - r, np.maximum(p0, p1) + r
        box_lo, box_hi = self._local_box
        if self._local is None or (lo < box_lo).any() or (hi > box_hi).any():
            box_lo, box_hi = lo - _LOCAL_MARGIN, hi + _LOCAL_MARGIN
            self._local = self.footprints.near(box_lo, box_hi, 0.0)
            self._local_box = (box_lo, box_hi)
        return self._local

    def _sweep(self, p0: np.ndarray, p1: np.ndarray) -> float:
        """Fraction of the motion p0 -> p1 completed before contact. Motions inside a ball around
        a past position whose radius is that position's clearance (distance to the nearest
        obstacle minus the robot radius) are free without a sweep."""
        c, free_r = self._free
        if np.linalg.norm(p1 - c) < free_r and np.linalg.norm(p0 - c) < free_r:
            return 1.0
        local = self._nearby(p0, p1)
        # shapes outside the cached box do not meet it, so they are at least as far as its edge
        box_lo, box_hi = self._local_box
        edge = float(min((p0 - box_lo).min(), (box_hi - p0).min()))
        clear = min(float(local.distance(p0[None])[0]) if local.n_shapes else np.inf, edge) - self.cfg.radius
        self._free = (p0.copy(), clear)
        if clear > np.linalg.norm(p1 - p0):
            return 1.0
        return local.sweep(p0, p1, self.cfg.radius)[0]

    def step(self, v: float, w: float, dt: float | None = None) -> bool:
        """Integrates one unicycle step; returns True if the motion was stopped by a collision."""
        dt = self.cfg.sim_dt if dt is None else dt
        v = clamp(float(v), self.cfg.max_speed)
        w = clamp(float(w), self.max_turn)
        yaw_mid = self.pose.yaw + 0.5 * w * dt
        p0 = self.pose.xy
        disp = v * dt * np.array([np.cos(yaw_mid), np.sin(yaw_mid)])
        collided = False
        dist = float(np.linalg.norm(disp))
        if dist > 1e-12:
            t = self._sweep(p0, p0 + disp)
            if t < 1.0:
                collided = True
                self.collisions += 1
                t = max(0.0, t - _BACKOFF / dist)
            p1 = p0 + t * disp
            self.path_length += float(np.linalg.norm(p1 - p0))
            self.pose.x, self.pose.y = float(p1[0]), float(p1[1])
        self.pose.yaw = float(wrap_angle(self.pose.yaw + w * dt))
        return collided


@dataclass
class ExecutionResult:
    """What happened while executing a trajectory."""

    poses: np.ndarray  # (S + 1, 3) world poses at every sim step, start included
    reached: np.ndarray  # (K,) pose at the end of each waypoint's time slot
    collided: bool
    steps_executed: int  # waypoints whose slot ran to completion
    sim_steps: int = 0
    collision_owner: int | None = None
    extra: dict = field(default_factory=dict)


class TrajectoryController:
    """Tracks a local-frame waypoint trajectory under the robot's speed and turn-rate limits."""

    def __init__(self, cfg: ControllerConfig, robot_cfg: RobotConfig) -> None:
        self.cfg = cfg
        self.robot_cfg = robot_cfg
        self.substeps = max(1, int(round(cfg.waypoint_dt / robot_cfg.sim_dt)))

    @staticmethod
    def validate(trajectory: np.ndarray) -> np.ndarray:
        traj = np.asarray(trajectory, dtype=np.float64)
        if traj.ndim != 2 or traj.shape[1] != 4:
            raise AQFError(f"trajectory must have shape (K, 4) = (x, y, yaw_dx, yaw_dy), got {traj.shape}")
        if not np.isfinite(traj).all():
            raise AQFError("trajectory contains NaN or inf")
        return traj

    def command(self, pose: Pose, target_xy: np.ndarray, target_yaw: float) -> tuple[float, float]:
        """Velocity command (v, w) driving ``pose`` towards the target for one sim step."""
        dt = self.robot_cfg.sim_dt
        max_w = np.deg2rad(self.robot_cfg.max_turn_rate_deg)
        delta = target_xy - pose.xy
        dist = float(np.linalg.norm(delta))
        if dist <= self.cfg.position_tolerance:
            err = wrap_angle(target_yaw - pose.yaw)
            return 0.0, clamp(float(err) / dt, max_w)
        err = wrap_angle(np.arctan2(delta[1], delta[0]) - pose.yaw)
        if abs(err) > np.deg2rad(self.cfg.turn_in_place_deg):
            return 0.0, clamp(float(err) / dt, max_w)
        v = min(self.robot_cfg.max_speed, dist / dt) * max(0.0, np.cos(err))
        return float(v), clamp(self.cfg.heading_gain * float(err), max_w)

    def execute(self, robot: Robot, trajectory: np.ndarray, n_steps: int | None = None) -> ExecutionResult:
        """Executes the first ``n_steps`` waypoints (all by default); stops at the first collision."""
        traj = self.validate(trajectory)
        k = len(traj) if n_steps is None else max(0, min(int(n_steps), len(traj)))
        origin = Pose(robot.pose.x, robot.pose.y, robot.pose.yaw)
        targets = local_to_world(origin, traj[:k, :2])
        yaws = origin.yaw + np.arctan2(traj[:k, 3], traj[:k, 2])
        poses = [robot.pose.as_array()]
        reached = []
        for i in range(k):
            for _ in range(self.substeps):
                v, w = self.command(robot.pose, targets[i], float(yaws[i]))
                hit = robot.step(v, w)
                poses.append(robot.pose.as_array())
                if hit:
                    reached.append(robot.pose.as_array())
                    return ExecutionResult(np.asarray(poses), np.asarray(reached), True, i, len(poses) - 1)
            reached.append(robot.pose.as_array())
        return ExecutionResult(np.asarray(poses), np.asarray(reached).reshape(-1, 3), False, k, len(poses) - 1)
