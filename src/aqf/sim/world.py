"""``World``: one scene with its collision geometry, navigation grid, goals and (lazily) a renderer.

Goal handling follows Habitat ObjectNav: each goal object has *view points*, the navigable
positions within ``view_point_radius`` of its footprint from which it is in line of sight; the
distance to goal is the geodesic distance to the nearest view point of any instance of the goal
category; success = the agent calls stop with that distance <= ``success_distance``; SPL =
success * l_opt / max(l_opt, l_agent).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from aqf.errors import UnreachableGoalError
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.navmesh import NavGrid, PlannedPath
from aqf.sim.objects import check_category
from aqf.sim.robot import Pose, Robot, TrajectoryController
from aqf.sim.scene import SceneSpec


@dataclass
class GoalSet:
    """View points of every instance of one category. ``cells``: flat grid indices."""

    category: str
    object_ids: list[int]
    view_points: dict[int, np.ndarray]  # object index -> (V, 2) xy
    cells: np.ndarray
    field: np.ndarray  # metric geodesic distance of each cell to the nearest view point
    object_cells: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)  # per instance
    object_fields: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)  # per instance, lazily


class World:
    def __init__(self, scene: SceneSpec, cfg: SimConfig) -> None:
        self.scene = scene
        self.cfg = cfg
        self.footprints = scene.footprints()
        pc = cfg.planner
        self.grid = NavGrid(
            self.footprints, scene.lo, scene.hi, pc.cell_size, cfg.robot.radius, pc.clearance, pc.clearance_cost
        )
        self.controller = TrajectoryController(cfg.controller, cfg.robot)
        self._goals: dict[str, GoalSet] = {}
        self._renderer = None

    # ------------------------------------------------------------------ goals
    def view_points(self, object_index: int) -> np.ndarray:
        """Metric-free cell centres within the view radius of the object that see it (2-D line of sight)."""
        obj = self.scene.objects[object_index]
        fp = self.footprints
        mask = fp.owners() == object_index
        if not mask.any():
            return np.zeros((0, 2))
        radius = self.cfg.episode.view_point_radius
        reach = radius + float(np.max(obj.size[:2]))
        near = np.nonzero(
            self.grid.free_metric & (np.abs(self.grid.centers - np.asarray(obj.center)[None]).max(axis=1) <= reach)
        )[0]
        d_obj = fp.shape_distances(self.grid.centers[near])[:, mask].min(axis=1)
        cand = near[d_obj <= radius]
        if len(cand) == 0:
            return np.zeros((0, 2))
        target = np.repeat(np.asarray(obj.center, dtype=np.float64)[None], len(cand), 0)
        _, owner = fp.first_hits(self.grid.centers[cand], target)
        visible = (owner == object_index) | (owner == -2)
        return self.grid.centers[cand[visible]]

    def goals(self, category: str) -> GoalSet:
        check_category(category)
        if category not in self._goals:
            ids, vps, obj_cells = [], {}, {}
            for obj in self.scene.objects_of(category):
                pts = self.view_points(obj.index)
                if len(pts) == 0:
                    continue
                ids.append(obj.index)
                vps[obj.index] = pts
                obj_cells[obj.index] = np.unique(np.asarray([self.grid.cell_of(p) for p in pts], dtype=np.int64))
            cells_arr = (
                np.unique(np.concatenate(list(obj_cells.values()))) if obj_cells else np.zeros(0, dtype=np.int64)
            )
            field = self.grid.distance_field(cells_arr)
            self._goals[category] = GoalSet(category, ids, vps, cells_arr, field, obj_cells)
        return self._goals[category]

    def distance_to_goal(self, category: str, xy) -> float:
        """Geodesic distance (m) to the nearest view point of any ``category`` instance (inf if none)."""
        return self.grid.distance_at(self.goals(category).field, xy)

    def closest_goal_object(self, category: str, xy) -> int | None:
        """Index of the ``category`` instance whose view points are geodesically nearest to ``xy``."""
        goals = self.goals(category)
        best, best_id = np.inf, None
        for oid in goals.object_ids:
            if oid not in goals.object_fields:
                goals.object_fields[oid] = self.grid.distance_field(goals.object_cells[oid])
            d = self.grid.distance_at(goals.object_fields[oid], xy)
            if d < best:
                best, best_id = d, oid
        return best_id

    def is_success(self, category: str, xy) -> bool:
        return self.distance_to_goal(category, xy) <= self.cfg.episode.success_distance

    def plan_to_goal(self, start_xy, category: str) -> PlannedPath:
        goals = self.goals(category)
        if len(goals.cells) == 0:
            raise UnreachableGoalError(f"no reachable view point of a '{category}' in {self.scene.name}")
        return self.grid.plan(start_xy, goals.cells)

    # ------------------------------------------------------------------ robot / rendering
    def make_robot(self, pose: Pose) -> Robot:
        return Robot(self.footprints, self.cfg.robot, pose)

    def renderer(self, seed: int = 0):
        if self._renderer is None:
            from aqf.sim.render import SceneRenderer  # GL only when images are asked for

            self._renderer = SceneRenderer(self.scene, self.cfg.camera, self.cfg.render, seed=seed)
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def spl(success: bool, shortest: float, travelled: float) -> float:
    """Success weighted by path length (Anderson et al. 2018), as Habitat computes it."""
    if not success:
        return 0.0
    return float(shortest / max(shortest, travelled, 1e-9))
