"""Motion semantics of a local-frame trajectory: the one set of rules shared by the instruction
labeler (which template describes a chunk) and the action-direction metric (which way a predicted
trajectory goes).

A chunk is H steps of (x, y, yaw_dx, yaw_dy) in the frame of the current pose (x forward, y left,
metres) with a validity mask. The rules read four features of the valid steps:

* ``path_length``: length of the polyline origin -> step 1 -> ... -> last valid step;
* ``heading_change``: accumulated heading change (sum of wrapped step-to-step changes), so a
  full U-turn reads as +-180 degrees rather than wrapping to 0;
* ``bearing``: direction of the final valid waypoint from the origin (0 when it is too close);
* ``max_step_turn``: the largest heading change between two consecutive steps (abruptness).

Rules, first match wins (all thresholds live in :class:`MotionThresholds`):

1. ``stop``: no valid step, or path_length < stop_distance and |heading_change| < stop_turn_deg.
2. ``turn_around`` (direction ``back``): |heading_change| >= turn_around_deg, or the final waypoint
   lies behind the robot (x < -backward_distance) — the robot never drives backwards, so a target
   behind it means going back.
3. side = sign(heading_change) when |heading_change| >= side_turn_deg, else sign(bearing).
4. |heading_change| >= sharp_turn_deg: ``arc`` when the turn is gradual (max_step_turn <
   abrupt_step_deg and path_length >= arc_min_length), else ``make a sharp turn``.
5. |heading_change| >= arc_min_turn_deg and gradual and path_length >= arc_min_length: ``arc``.
6. max(|heading_change|, |bearing|) >= turn_deg: ``turn``.
7. max(|heading_change|, |bearing|) >= veer_deg: ``veer slightly``.
8. otherwise ``move forward``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from aqf.errors import ConfigError

Direction = Literal["left", "right", "straight", "back", "stop"]
DIRECTIONS: tuple[str, ...] = ("left", "right", "straight", "back", "stop")
MOTION_TEMPLATES: tuple[str, ...] = ("move_forward", "veer", "turn", "sharp_turn", "arc", "turn_around", "stop")
SIDED_TEMPLATES: tuple[str, ...] = ("veer", "turn", "sharp_turn", "arc")


@dataclass
class MotionThresholds:
    """Thresholds of the trajectory-interpretation rules (metres, degrees)."""

    stop_distance: float = (
        0.05  # m: "standing still" (0.15 before labeling version 2 stopped agents short of the 0.1 m success radius)
    )
    stop_turn_deg: float = 20.0
    turn_around_deg: float = 135.0
    backward_distance: float = 0.3
    side_turn_deg: float = 10.0
    sharp_turn_deg: float = 80.0
    arc_min_turn_deg: float = 40.0
    arc_min_length: float = 1.0
    abrupt_step_deg: float = 30.0  # one 0.5 s step turning this much = 60 deg/s: an abrupt turn
    turn_deg: float = 30.0
    veer_deg: float = 10.0
    min_bearing_distance: float = 0.3  # final waypoints closer than this have no bearing
    straight_deg: float = 15.0  # object bearings within this are "straight" (object templates)

    def __post_init__(self) -> None:
        if not (0 < self.veer_deg < self.turn_deg < self.sharp_turn_deg < self.turn_around_deg <= 180):
            raise ConfigError(
                "motion thresholds must satisfy 0 < veer_deg < turn_deg < sharp_turn_deg < "
                f"turn_around_deg <= 180, got {self.veer_deg}, {self.turn_deg}, "
                f"{self.sharp_turn_deg}, {self.turn_around_deg}"
            )
        if not (0 < self.arc_min_turn_deg <= self.sharp_turn_deg):
            raise ConfigError(f"arc_min_turn_deg must be in (0, sharp_turn_deg], got {self.arc_min_turn_deg}")
        for name in (
            "stop_distance",
            "stop_turn_deg",
            "backward_distance",
            "side_turn_deg",
            "arc_min_length",
            "abrupt_step_deg",
            "min_bearing_distance",
            "straight_deg",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"motion threshold {name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class MotionFeatures:
    path_length: float  # m
    heading_change_deg: float  # accumulated, signed (left positive)
    bearing_deg: float  # of the final valid waypoint, signed (left positive)
    max_step_turn_deg: float
    end_x: float
    end_y: float
    valid_steps: int


@dataclass(frozen=True)
class MotionSemantics:
    template: str  # one of MOTION_TEMPLATES
    side: Literal["left", "right"] | None
    direction: str  # one of DIRECTIONS
    features: MotionFeatures


def motion_features(
    actions: np.ndarray, mask: np.ndarray | None = None, min_bearing_distance: float = 0.3
) -> MotionFeatures:
    """Features of a chunk ``actions`` (H, 4) with validity ``mask`` (H,) (all valid when None)."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 4:
        raise ValueError(f"actions must have shape (H, 4), got {a.shape}")
    valid = np.ones(len(a), bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
    if len(valid) != len(a):
        raise ValueError(f"mask has {len(valid)} steps but actions have {len(a)}")
    a = a[valid]
    if len(a) == 0:
        return MotionFeatures(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
    pts = np.vstack([[0.0, 0.0], a[:, :2]])
    path_length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    heading = np.concatenate([[0.0], np.arctan2(a[:, 3], a[:, 2])])
    steps = np.angle(np.exp(1j * np.diff(heading)))
    end = a[-1, :2]
    bearing = float(np.arctan2(end[1], end[0])) if np.linalg.norm(end) >= min_bearing_distance else 0.0
    return MotionFeatures(
        path_length=path_length,
        heading_change_deg=float(np.rad2deg(steps.sum())),
        bearing_deg=float(np.rad2deg(bearing)),
        max_step_turn_deg=float(np.rad2deg(np.abs(steps).max())),
        end_x=float(end[0]),
        end_y=float(end[1]),
        valid_steps=int(len(a)),
    )


def motion_semantics(
    actions: np.ndarray, mask: np.ndarray | None = None, th: MotionThresholds | None = None
) -> MotionSemantics:
    """Applies the rules of the module docstring to one chunk."""
    th = th or MotionThresholds()
    f = motion_features(actions, mask, th.min_bearing_distance)
    dpsi, beta = f.heading_change_deg, f.bearing_deg
    if f.valid_steps == 0 or (f.path_length < th.stop_distance and abs(dpsi) < th.stop_turn_deg):
        return MotionSemantics("stop", None, "stop", f)
    if abs(dpsi) >= th.turn_around_deg or f.end_x < -th.backward_distance:
        return MotionSemantics("turn_around", None, "back", f)
    signal = dpsi if abs(dpsi) >= th.side_turn_deg else beta
    side = "left" if signal > 0 else "right"
    gradual = f.max_step_turn_deg < th.abrupt_step_deg and f.path_length >= th.arc_min_length
    if abs(dpsi) >= th.sharp_turn_deg:
        return MotionSemantics("arc" if gradual else "sharp_turn", side, side, f)
    if abs(dpsi) >= th.arc_min_turn_deg and gradual:
        return MotionSemantics("arc", side, side, f)
    angle = max(abs(dpsi), abs(beta))
    if angle >= th.turn_deg:
        return MotionSemantics("turn", side, side, f)
    if angle >= th.veer_deg:
        return MotionSemantics("veer", side, side, f)
    return MotionSemantics("move_forward", None, "straight", f)


def trajectory_direction(
    actions: np.ndarray, mask: np.ndarray | None = None, th: MotionThresholds | None = None
) -> str:
    """Direction (left / right / straight / back / stop) of a trajectory, for action-direction metrics."""
    return motion_semantics(actions, mask, th).direction


def bearing_direction(bearing_rad: float, th: MotionThresholds | None = None) -> str:
    """Direction of a landmark at ``bearing_rad`` in the local frame (left positive)."""
    th = th or MotionThresholds()
    deg = float(np.rad2deg(bearing_rad))
    if abs(deg) >= th.turn_around_deg:
        return "back"
    if abs(deg) <= th.straight_deg:
        return "straight"
    return "left" if deg > 0 else "right"
