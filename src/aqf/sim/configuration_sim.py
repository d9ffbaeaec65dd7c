"""Config dataclasses of the simulator (``aqf.sim``). Units: metres, seconds, degrees where named.

Defaults document the robot: a disc of radius 0.18 m (LoCoBot-sized) carrying an RGB camera 1.0 m
above the floor, 79 degrees horizontal field of view, 224x224 pixels, driven as a unicycle at up to
0.5 m/s and 90 deg/s, simulated at 20 Hz. Each ``__post_init__`` rejects impossible values.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from aqf.errors import require as _check


def _check_range(name: str, lo_hi: tuple[float, float], lo: float = 0.0) -> None:
    a, b = lo_hi
    _check(lo <= a <= b, f"{name} must be an ordered range with {lo} <= min <= max, got {list(lo_hi)}")


@dataclass
class SceneConfig:
    """Procedural apartment generator (see ``aqf.sim.layout``)."""

    width_range: tuple[float, float] = (10.0, 15.0)  # apartment extent along x
    depth_range: tuple[float, float] = (8.0, 12.0)  # apartment extent along y
    min_room_side: float = 3.0
    max_rooms: int = 6
    corridor_prob: float = 0.5  # chance of a corridor strip across the apartment
    corridor_width: float = 1.6
    wall_height: float = 2.5
    wall_thickness: float = 0.1
    door_width_range: tuple[float, float] = (0.9, 1.1)
    extra_door_prob: float = 0.35  # chance of a door between adjacent rooms beyond the spanning tree
    furniture_per_room: tuple[int, int] = (3, 6)
    max_attempts: int = 20  # layout resamples before giving up

    def __post_init__(self) -> None:
        _check_range("width_range", self.width_range, 4.0)
        _check_range("depth_range", self.depth_range, 4.0)
        _check(
            2.0 <= self.min_room_side <= min(self.width_range[0], self.depth_range[0]),
            f"min_room_side must lie in [2, smallest apartment side], got {self.min_room_side}",
        )
        _check(1 <= self.max_rooms <= 16, f"max_rooms must be in [1, 16], got {self.max_rooms}")
        _check(0.0 <= self.corridor_prob <= 1.0, f"corridor_prob must be in [0, 1], got {self.corridor_prob}")
        _check(1.0 <= self.corridor_width <= 3.0, f"corridor_width must be in [1, 3], got {self.corridor_width}")
        _check(1.0 <= self.wall_height <= 5.0, f"wall_height must be in [1, 5], got {self.wall_height}")
        _check(0.02 <= self.wall_thickness <= 0.5, f"wall_thickness must be in [0.02, 0.5], got {self.wall_thickness}")
        _check_range("door_width_range", self.door_width_range, 0.6)
        _check(0.0 <= self.extra_door_prob <= 1.0, f"extra_door_prob must be in [0, 1], got {self.extra_door_prob}")
        _check(
            0 <= self.furniture_per_room[0] <= self.furniture_per_room[1] <= 12,
            f"furniture_per_room must be an ordered range within [0, 12], got {list(self.furniture_per_room)}",
        )
        _check(self.max_attempts >= 1, f"max_attempts must be >= 1, got {self.max_attempts}")


@dataclass
class RobotConfig:
    """Kinematic base: a disc on the floor, unicycle motion with speed and turn-rate limits."""

    radius: float = 0.18
    max_speed: float = 0.5  # m/s
    max_turn_rate_deg: float = 90.0  # deg/s
    sim_dt: float = 0.05  # s, integration step of the controller

    def __post_init__(self) -> None:
        _check(0.05 <= self.radius <= 0.5, f"radius must be in [0.05, 0.5] m, got {self.radius}")
        _check(0.0 < self.max_speed <= 3.0, f"max_speed must be in (0, 3] m/s, got {self.max_speed}")
        _check(
            0.0 < self.max_turn_rate_deg <= 720.0,
            f"max_turn_rate_deg must be in (0, 720], got {self.max_turn_rate_deg}",
        )
        _check(0.001 <= self.sim_dt <= 0.5, f"sim_dt must be in [0.001, 0.5] s, got {self.sim_dt}")


@dataclass
class CameraConfig:
    """Forward-looking RGB camera on the robot."""

    width: int = 224
    height: int = 224
    hfov_deg: float = 79.0
    height_m: float = 1.0  # above the floor
    pitch_deg: float = 0.0  # negative looks down

    def __post_init__(self) -> None:
        _check(16 <= self.width <= 2048, f"width must be in [16, 2048] px, got {self.width}")
        _check(16 <= self.height <= 2048, f"height must be in [16, 2048] px, got {self.height}")
        _check(20.0 <= self.hfov_deg <= 150.0, f"hfov_deg must be in [20, 150], got {self.hfov_deg}")
        _check(0.1 <= self.height_m <= 2.4, f"height_m must be in [0.1, 2.4] m, got {self.height_m}")
        _check(-60.0 <= self.pitch_deg <= 60.0, f"pitch_deg must be in [-60, 60], got {self.pitch_deg}")


@dataclass
class ControllerConfig:
    """Executes a local-frame waypoint trajectory; one waypoint per ``waypoint_dt`` seconds."""

    waypoint_dt: float = 0.5  # s between consecutive action steps (8 steps = 4 s)
    position_tolerance: float = 0.03  # m
    heading_gain: float = 3.0  # proportional turn-rate gain (1/s)
    turn_in_place_deg: float = 50.0  # heading errors above this are corrected before driving

    def __post_init__(self) -> None:
        _check(0.05 <= self.waypoint_dt <= 5.0, f"waypoint_dt must be in [0.05, 5] s, got {self.waypoint_dt}")
        _check(
            0.0 < self.position_tolerance <= 0.5,
            f"position_tolerance must be in (0, 0.5] m, got {self.position_tolerance}",
        )
        _check(0.0 < self.heading_gain <= 50.0, f"heading_gain must be in (0, 50], got {self.heading_gain}")
        _check(
            0.0 < self.turn_in_place_deg <= 180.0,
            f"turn_in_place_deg must be in (0, 180], got {self.turn_in_place_deg}",
        )


@dataclass
class PlannerConfig:
    """Occupancy grid, geodesic distances and the expert's path planner."""

    cell_size: float = 0.1  # m
    clearance: float = 0.12  # m kept free beyond the robot radius by planned paths
    clearance_cost: float = 2.0  # extra cost near obstacles (0 = pure shortest path)
    lookahead: float = 0.45  # m, pure-pursuit lookahead of the expert

    def __post_init__(self) -> None:
        _check(0.02 <= self.cell_size <= 0.5, f"cell_size must be in [0.02, 0.5] m, got {self.cell_size}")
        _check(0.0 <= self.clearance <= 1.0, f"clearance must be in [0, 1] m, got {self.clearance}")
        _check(self.clearance_cost >= 0.0, f"clearance_cost must be >= 0, got {self.clearance_cost}")
        _check(0.05 <= self.lookahead <= 3.0, f"lookahead must be in [0.05, 3] m, got {self.lookahead}")


@dataclass
class EpisodeConfig:
    """ObjectNav episodes and the Habitat success rule."""

    success_distance: float = 0.1  # m to the nearest goal view point (Habitat ObjectNav: 0.1)
    view_point_radius: float = 1.0  # m from the object's footprint
    min_geodesic: float = 1.5  # m
    max_steps: int = 500  # policy steps before an episode is cut
    max_resamples: int = 200  # rejected candidates before a generator gives up

    def __post_init__(self) -> None:
        _check(0.0 < self.success_distance <= 2.0, f"success_distance must be in (0, 2] m, got {self.success_distance}")
        _check(
            0.2 <= self.view_point_radius <= 3.0,
            f"view_point_radius must be in [0.2, 3] m, got {self.view_point_radius}",
        )
        _check(self.min_geodesic >= 0.0, f"min_geodesic must be >= 0, got {self.min_geodesic}")
        _check(self.max_steps >= 1, f"max_steps must be >= 1, got {self.max_steps}")
        _check(self.max_resamples >= 1, f"max_resamples must be >= 1, got {self.max_resamples}")


@dataclass
class RenderConfig:
    backend: Literal["auto", "egl", "osmesa"] = "auto"
    shadows: bool = False  # shadows cost ~40% of the frame rate on software GL


@dataclass
class SimConfig:
    scene: SceneConfig = field(default_factory=SceneConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        _check(
            self.planner.cell_size <= self.robot.radius,
            f"planner.cell_size ({self.planner.cell_size}) must not exceed robot.radius ({self.robot.radius})",
        )
