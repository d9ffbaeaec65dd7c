"""Occupancy grid, geodesic distances and the expert's planner.

The grid stores, for each cell centre, the exact distance to the nearest obstacle (from
:class:`~aqf.sim.geometry.Footprints`). Two free masks derive from it: ``metric`` (the robot's disc
fits: used for geodesic distance, success and SPL, as Habitat's navmesh is) and ``plan`` (the disc
plus ``clearance`` fits: where the expert plans). Shortest paths use a 16-connected grid graph
(8 neighbours plus knight moves, max length error ~3% vs. the true geodesic), solved with scipy's
Dijkstra — equivalent to A* for optimality, and one solve gives distances to a whole goal set.
Planned cell paths are string-pulled with exact swept-disc checks, so the expert follows straight,
collision-free segments that keep the clearance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from aqf.errors import UnreachableGoalError
from aqf.sim.geometry import Footprints

_OFFSETS = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
    (1, 2),
    (2, 1),
    (-1, 2),
    (-2, 1),
    (1, -2),
    (2, -1),
    (-1, -2),
    (-2, -1),
]


@dataclass
class PlannedPath:
    """A collision-free polyline from ``start`` to a goal cell. ``points``: (K, 2) world xy."""

    points: np.ndarray
    length: float
    goal_cell: int


class NavGrid:
    """Occupancy grid over a scene's footprints.

    Args:
        footprints: the scene's obstacles.
        lo, hi: world bounds of the area to grid (xy).
        cell_size: metres per cell.
        robot_radius: disc radius of the robot.
        clearance: extra free margin required for planned paths.
        clearance_cost: extra per-metre cost near obstacles when planning (0 = shortest path).
    """

    def __init__(
        self,
        footprints: Footprints,
        lo,
        hi,
        cell_size: float,
        robot_radius: float,
        clearance: float,
        clearance_cost: float = 0.0,
    ) -> None:
        self.footprints = footprints
        self.cell = float(cell_size)
        self.radius = float(robot_radius)
        self.clearance = float(clearance)
        self.origin = np.asarray(lo, dtype=np.float64) - self.cell
        span = np.asarray(hi, dtype=np.float64) - self.origin + self.cell
        self.nx, self.ny = int(np.ceil(span[0] / self.cell)), int(np.ceil(span[1] / self.cell))
        xs = self.origin[0] + (np.arange(self.nx) + 0.5) * self.cell
        ys = self.origin[1] + (np.arange(self.ny) + 0.5) * self.cell
        gx, gy = np.meshgrid(xs, ys)
        self.centers = np.stack([gx.ravel(), gy.ravel()], axis=1)  # (ny*nx, 2), row-major in y
        # Exact distances, clamped where they no longer matter (beyond radius + clearance + 1 m).
        cap = self.radius + self.clearance + 1.0
        self.sdf = footprints.distance_grid(self.origin, self.cell, self.nx, self.ny, cap).ravel()
        self.free_metric = self.sdf > self.radius
        self.free_plan = self.sdf > self.radius + self.clearance
        self._clearance_cost = float(clearance_cost)
        self._graphs: dict[bool, object] = {}
        self._trees: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}  # goal set -> (dist, pred)
        self._components: np.ndarray | None = None

    def graph(self, plan: bool):
        """Sparse 16-connected graph over metric-free (plan=False) or plan-free cells, built lazily."""
        if plan not in self._graphs:
            self._graphs[plan] = self._graph(
                self.free_plan if plan else self.free_metric, self._clearance_cost if plan else 0.0
            )
        return self._graphs[plan]

    # ------------------------------------------------------------------ indexing
    def cell_of(self, xy) -> int:
        """Flat index of the cell containing ``xy`` (clipped to the grid)."""
        # scalar arithmetic: np.clip on two scalars cost ~25 us, this runs ~10^5 times per split
        i = math.floor((float(xy[0]) - float(self.origin[0])) / self.cell)
        j = math.floor((float(xy[1]) - float(self.origin[1])) / self.cell)
        return min(max(j, 0), self.ny - 1) * self.nx + min(max(i, 0), self.nx - 1)

    def cells_within(self, xy, radius: float) -> np.ndarray:
        d = np.linalg.norm(self.centers - np.asarray(xy, dtype=np.float64)[None], axis=1)
        return np.nonzero(d <= radius)[0]

    def _graph(self, free: np.ndarray, cost: float):
        grid = free.reshape(self.ny, self.nx)
        rows, cols, weights = [], [], []
        idx = np.arange(self.nx * self.ny).reshape(self.ny, self.nx)
        clear = np.clip(self.sdf - self.radius, 0.0, None).reshape(self.ny, self.nx)
        for di, dj in _OFFSETS:
            # source (j, i) -> target (j + dj, i + di); all cells the move sweeps over must be free
            j0, j1 = max(0, -dj), self.ny - max(0, dj)
            i0, i1 = max(0, -di), self.nx - max(0, di)
            ok = grid[j0:j1, i0:i1] & grid[j0 + dj : j1 + dj, i0 + di : i1 + di]
            if abs(di) + abs(dj) >= 2:
                for ci, cj in _swept_cells(di, dj):
                    ok &= grid[j0 + cj : j1 + cj, i0 + ci : i1 + ci]
            src = idx[j0:j1, i0:i1][ok]
            dst = idx[j0 + dj : j1 + dj, i0 + di : i1 + di][ok]
            length = self.cell * float(np.hypot(di, dj))
            w = np.full(len(src), length)
            if cost > 0.0:
                c_mid = 0.5 * (clear.ravel()[src] + clear.ravel()[dst])
                w = w * (1.0 + cost * np.exp(-c_mid / 0.25))
            rows.append(src)
            cols.append(dst)
            weights.append(w)
        n = self.nx * self.ny
        return coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()

    # ------------------------------------------------------------------ distances
    def distance_field(self, sources: np.ndarray, *, plan: bool = False) -> np.ndarray:
        """Geodesic distance (metres) from every cell to the nearest source cell; inf if unreachable."""
        sources = np.asarray(sources, dtype=np.int64)
        if len(sources) == 0:
            return np.full(self.nx * self.ny, np.inf)
        return dijkstra(self.graph(plan), directed=True, indices=sources, min_only=True)

    def distances_at(self, field: np.ndarray, xy) -> np.ndarray:
        """Vectorised :meth:`distance_at` for (N, 2) points."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        i = np.clip(np.floor((xy[:, 0] - self.origin[0]) / self.cell).astype(np.int64), 0, self.nx - 1)
        j = np.clip(np.floor((xy[:, 1] - self.origin[1]) / self.cell).astype(np.int64), 0, self.ny - 1)
        best = np.full(len(xy), np.inf)
        for dj in (-1, 0, 1):
            for di in (-1, 0, 1):
                jj, ii = j + dj, i + di
                ok = (jj >= 0) & (jj < self.ny) & (ii >= 0) & (ii < self.nx)
                k = np.where(ok, jj * self.nx + ii, 0)
                hop = np.linalg.norm(self.centers[k] - xy, axis=1)
                best = np.minimum(best, np.where(ok, field[k] + hop, np.inf))
        return best

    def distance_at(self, field: np.ndarray, xy) -> float:
        """Geodesic distance of a continuous point: min over nearby free cells of field + straight hop."""
        xy = np.asarray(xy, dtype=np.float64)
        c = self.cell_of(xy)
        j, i = divmod(c, self.nx)
        best = np.inf
        for dj in (-1, 0, 1):
            for di in (-1, 0, 1):
                jj, ii = j + dj, i + di
                if 0 <= jj < self.ny and 0 <= ii < self.nx:
                    k = jj * self.nx + ii
                    if np.isfinite(field[k]):
                        best = min(best, field[k] + float(np.linalg.norm(self.centers[k] - xy)))
        return float(best)

    def components(self) -> np.ndarray:
        """Connected-component label of each plan-free cell (-1 for blocked cells)."""
        if self._components is None:
            # 8-connected labelling of the plan-free mask (the plan graph only adds knight moves,
            # which never join regions that 8-connectivity keeps apart)
            labels, _ = ndimage.label(self.free_plan.reshape(self.ny, self.nx), structure=np.ones((3, 3)))
            self._components = np.where(self.free_plan, labels.ravel() - 1, -1)
        return self._components

    def is_free(self, xy, *, plan: bool = False) -> bool:
        d = float(self.footprints.distance(np.asarray(xy, dtype=np.float64)[None])[0])
        return d > self.radius + (self.clearance if plan else 0.0)

    # ------------------------------------------------------------------ planning
    def plan(self, start, goal_cells: np.ndarray) -> PlannedPath:
        """Collision-free path with clearance from ``start`` to the nearest of ``goal_cells``.

        Raises:
            UnreachableGoalError: when no goal cell is reachable from the start.
        """
        start = np.asarray(start, dtype=np.float64)
        goal_cells = np.asarray(goal_cells, dtype=np.int64)
        goal_cells = goal_cells[self.free_plan[goal_cells]]
        if len(goal_cells) == 0:
            raise UnreachableGoalError("no goal cell keeps the planner's clearance")
        dist, pred = self._goal_tree(goal_cells)
        entry = self._entry_cell(start, dist)
        if entry is None:
            raise UnreachableGoalError(f"no collision-free path from ({start[0]:.2f}, {start[1]:.2f}) to the goal")
        cells = [entry]
        while pred[cells[-1]] >= 0:
            cells.append(int(pred[cells[-1]]))
        pts = np.vstack([start[None], self.centers[cells]])
        pts = self._string_pull(pts)
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        return PlannedPath(points=pts, length=length, goal_cell=cells[-1])

    def _goal_tree(self, goal_cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances and predecessors of the planning graph towards ``goal_cells``; the last few goal
        sets are cached, since every replan towards the same goal reuses them."""
        key = goal_cells.tobytes()
        cache = self._trees
        if key not in cache:
            if len(cache) >= 8:
                cache.pop(next(iter(cache)))
            dist, pred, _ = dijkstra(
                self.graph(True), directed=False, indices=goal_cells, min_only=True, return_predecessors=True
            )
            cache[key] = (dist, pred)
        return cache[key]

    def _entry_cell(self, start: np.ndarray, dist: np.ndarray) -> int | None:
        """Reachable plan cell near ``start`` joined to it by a clear straight segment (cheapest total)."""
        cand = self.cells_within(start, 4.0 * self.cell)
        cand = cand[np.isfinite(dist[cand])]
        if len(cand) == 0:
            return None
        hop = np.linalg.norm(self.centers[cand] - start[None], axis=1)
        order = np.argsort(dist[cand] + hop)
        cand = cand[order][:12]
        t, _ = self.footprints.sweep_batch(np.repeat(start[None], len(cand), 0), self.centers[cand], self.radius)
        ok = cand[t >= 1.0]
        return int(ok[0]) if len(ok) else None

    def _string_pull(self, pts: np.ndarray) -> np.ndarray:
        """Greedy shortcutting: from each anchor jump to the farthest point reachable in a clear line
        that keeps half the clearance."""
        r = self.radius + 0.5 * self.clearance
        out = [pts[0]]
        i, n = 0, len(pts)
        while i < n - 1:
            cand = np.arange(i + 1, n)
            t, _ = self.footprints.sweep_batch(np.repeat(pts[i][None], len(cand), 0), pts[cand], r)
            clear = t >= 1.0
            # take the last index of the clear prefix (the first step is always taken)
            blocked = np.nonzero(~clear)[0]
            j = cand[max(0, (blocked[0] - 1) if len(blocked) else len(cand) - 1)]
            out.append(pts[j])
            i = int(j)
        return np.asarray(out)


def _swept_cells(di: int, dj: int) -> list[tuple[int, int]]:
    """Intermediate cells a diagonal or knight move passes next to (conservative corner check)."""
    if abs(di) == 1 and abs(dj) == 1:
        return [(di, 0), (0, dj)]
    if abs(di) == 2:
        s = int(np.sign(di))
        return [(s, 0), (s, dj)]
    s = int(np.sign(dj))
    return [(0, s), (di, s)]
