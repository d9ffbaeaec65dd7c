"""Exact 2-D collision geometry for a disc-shaped robot among extruded obstacles.

Every solid thing in a scene (wall segments, furniture parts, door leaves) is a vertical prism over an
oriented box or a circle in the floor plane, so robot-vs-world contact reduces exactly to disc-vs-box
and disc-vs-circle tests. Motion is checked as a *swept* disc: :meth:`Footprints.sweep` returns the
exact time of first contact along a straight segment, computed against the Minkowski sum of each
shape with the disc (two grown boxes and four corner circles for a box), so no speed can tunnel
through a thin wall.

Shapes are stored as arrays so each query is one vectorised numpy expression over all obstacles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_EPS = 1e-12


@dataclass
class Footprints:
    """Obstacle footprints in world coordinates (x, y metres).

    Attributes:
        box_center: (N, 2) box centres.
        box_half: (N, 2) half extents along the box's own x and y axes.
        box_yaw: (N,) box orientation (radians, CCW from world x).
        box_owner: (N,) index of the owning scene object, -1 for walls.
        circle_center: (M, 2) circle centres.
        circle_radius: (M,) radii.
        circle_owner: (M,) owning object index.
    """

    box_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    box_half: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    box_yaw: np.ndarray = field(default_factory=lambda: np.zeros((0,)))
    box_owner: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))
    circle_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    circle_radius: np.ndarray = field(default_factory=lambda: np.zeros((0,)))
    circle_owner: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))

    def __post_init__(self) -> None:
        self.box_center = np.asarray(self.box_center, dtype=np.float64).reshape(-1, 2)
        self.box_half = np.asarray(self.box_half, dtype=np.float64).reshape(-1, 2)
        self.box_yaw = np.asarray(self.box_yaw, dtype=np.float64).reshape(-1)
        self.box_owner = np.asarray(self.box_owner, dtype=np.int64).reshape(-1)
        self.circle_center = np.asarray(self.circle_center, dtype=np.float64).reshape(-1, 2)
        self.circle_radius = np.asarray(self.circle_radius, dtype=np.float64).reshape(-1)
        self.circle_owner = np.asarray(self.circle_owner, dtype=np.int64).reshape(-1)
        self._cos = np.cos(self.box_yaw)
        self._sin = np.sin(self.box_yaw)

    @property
    def n_shapes(self) -> int:
        return len(self.box_center) + len(self.circle_center)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (min_xy, max_xy) over all shapes."""
        ext_x = np.abs(self._cos) * self.box_half[:, 0] + np.abs(self._sin) * self.box_half[:, 1]
        ext_y = np.abs(self._sin) * self.box_half[:, 0] + np.abs(self._cos) * self.box_half[:, 1]
        lo = [self.box_center - np.stack([ext_x, ext_y], 1), self.circle_center - self.circle_radius[:, None]]
        hi = [self.box_center + np.stack([ext_x, ext_y], 1), self.circle_center + self.circle_radius[:, None]]
        lo_all = np.concatenate(lo) if self.n_shapes else np.zeros((1, 2))
        hi_all = np.concatenate(hi) if self.n_shapes else np.zeros((1, 2))
        return lo_all.min(0), hi_all.max(0)

    # ------------------------------------------------------------------ distances
    def _box_local(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, N) local coordinates of P points in each of the N boxes."""
        dx = points[:, None, 0] - self.box_center[None, :, 0]
        dy = points[:, None, 1] - self.box_center[None, :, 1]
        lx = dx * self._cos + dy * self._sin
        ly = -dx * self._sin + dy * self._cos
        return lx, ly

    def shape_distances(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of each point to each shape, (P, N + M); negative inside."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        lx, ly = self._box_local(points)
        qx = np.abs(lx) - self.box_half[None, :, 0]
        qy = np.abs(ly) - self.box_half[None, :, 1]
        outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        inside = np.minimum(np.maximum(qx, qy), 0.0)
        d_box = outside + inside
        d_circ = (
            np.hypot(
                points[:, None, 0] - self.circle_center[None, :, 0], points[:, None, 1] - self.circle_center[None, :, 1]
            )
            - self.circle_radius[None, :]
        )
        return np.concatenate([d_box, d_circ], axis=1)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from each point to the nearest obstacle surface, (P,); +inf if empty."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self.n_shapes == 0:
            return np.full(len(points), np.inf)
        return self.shape_distances(points).min(axis=1)

    def distance_grid(self, origin, cell: float, nx: int, ny: int, cap: float) -> np.ndarray:
        """Exact signed distance at the centres of an (ny, nx) grid, clamped to ``cap``.

        Each shape only updates the cells within ``cap`` of its bounding box, so the cost grows with
        the scene's size rather than (cells x shapes).
        """
        ox, oy = float(origin[0]), float(origin[1])
        out = np.full((ny, nx), float(cap))
        ext_x = np.abs(self._cos) * self.box_half[:, 0] + np.abs(self._sin) * self.box_half[:, 1]
        ext_y = np.abs(self._sin) * self.box_half[:, 0] + np.abs(self._cos) * self.box_half[:, 1]
        items = [(self.box_center[k], ext_x[k], ext_y[k], k, True) for k in range(len(self.box_center))]
        items += [
            (self.circle_center[k], self.circle_radius[k], self.circle_radius[k], k, False)
            for k in range(len(self.circle_center))
        ]
        for c, ex, ey, k, is_box in items:
            i0 = max(0, int(np.floor((c[0] - ex - cap - ox) / cell)))
            i1 = min(nx, int(np.ceil((c[0] + ex + cap - ox) / cell)) + 1)
            j0 = max(0, int(np.floor((c[1] - ey - cap - oy) / cell)))
            j1 = min(ny, int(np.ceil((c[1] + ey + cap - oy) / cell)) + 1)
            if i0 >= i1 or j0 >= j1:
                continue
            xs = ox + (np.arange(i0, i1) + 0.5) * cell - c[0]
            ys = oy + (np.arange(j0, j1) + 0.5) * cell - c[1]
            dx, dy = xs[None, :], ys[:, None]
            if is_box:
                cs, sn = self._cos[k], self._sin[k]
                qx = np.abs(dx * cs + dy * sn) - self.box_half[k, 0]
                qy = np.abs(-dx * sn + dy * cs) - self.box_half[k, 1]
                d = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0)
            else:
                d = np.hypot(dx, dy) - self.circle_radius[k]
            np.minimum(out[j0:j1, i0:i1], d, out=out[j0:j1, i0:i1])
        return out

    def near(self, lo, hi, margin: float) -> "Footprints":
        """The subset of shapes whose bounds come within ``margin`` of the box [lo, hi]."""
        lo = np.asarray(lo, dtype=np.float64) - margin
        hi = np.asarray(hi, dtype=np.float64) + margin
        ext_x = np.abs(self._cos) * self.box_half[:, 0] + np.abs(self._sin) * self.box_half[:, 1]
        ext_y = np.abs(self._sin) * self.box_half[:, 0] + np.abs(self._cos) * self.box_half[:, 1]
        bx = (
            (self.box_center[:, 0] + ext_x >= lo[0])
            & (self.box_center[:, 0] - ext_x <= hi[0])
            & (self.box_center[:, 1] + ext_y >= lo[1])
            & (self.box_center[:, 1] - ext_y <= hi[1])
        )
        r = self.circle_radius
        cx = (
            (self.circle_center[:, 0] + r >= lo[0])
            & (self.circle_center[:, 0] - r <= hi[0])
            & (self.circle_center[:, 1] + r >= lo[1])
            & (self.circle_center[:, 1] - r <= hi[1])
        )
        return Footprints(
            self.box_center[bx],
            self.box_half[bx],
            self.box_yaw[bx],
            self.box_owner[bx],
            self.circle_center[cx],
            self.circle_radius[cx],
            self.circle_owner[cx],
        )

    def owners(self) -> np.ndarray:
        return np.concatenate([self.box_owner, self.circle_owner])

    def disc_collides(self, xy: np.ndarray, radius: float) -> bool:
        """True if a disc of ``radius`` at ``xy`` overlaps any obstacle."""
        return bool(self.distance(np.asarray(xy, dtype=np.float64)[None])[0] < radius)

    # ------------------------------------------------------------------ sweeps
    def sweep(self, p0: np.ndarray, p1: np.ndarray, radius: float) -> tuple[float, int | None]:
        """Exact first contact of a disc moving in a straight line from ``p0`` to ``p1``.

        Returns:
            (t, owner): t in [0, 1] is the fraction of the motion completed at first contact (1.0 and
            owner None when the motion is free). A disc that already penetrates returns t = 0.
        """
        t, owner = self.sweep_batch(
            np.asarray(p0, dtype=np.float64)[None], np.asarray(p1, dtype=np.float64)[None], radius
        )
        return float(t[0]), (None if owner[0] < -1 else int(owner[0]))

    def sweep_batch(self, p0: np.ndarray, p1: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`sweep` for K segments: p0, p1 (K, 2) -> t (K,), owner (K,).

        ``owner`` is -2 where the motion is free, -1 for walls, else the object index.
        """
        p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 2)
        d = np.asarray(p1, dtype=np.float64).reshape(-1, 2) - p0
        k = len(p0)
        if self.n_shapes == 0:
            return np.ones(k), np.full(k, -2, dtype=np.int64)
        t_all = np.concatenate([self._sweep_boxes(p0, d, radius), self._sweep_circles(p0, d, radius)], axis=1)
        idx = np.argmin(t_all, axis=1)
        t = t_all[np.arange(k), idx]
        owner = np.where(t > 1.0, -2, self.owners()[idx])
        return np.clip(t, 0.0, 1.0), owner

    def _sweep_boxes(self, p0: np.ndarray, d: np.ndarray, r: float) -> np.ndarray:
        """(K, N) entry parameters of K moving discs into the N grown boxes."""
        n = len(self.box_center)
        if n == 0:
            return np.zeros((len(p0), 0))
        relx = p0[:, None, 0] - self.box_center[None, :, 0]
        rely = p0[:, None, 1] - self.box_center[None, :, 1]
        c, s = self._cos[None], self._sin[None]
        px, py = relx * c + rely * s, -relx * s + rely * c
        dx = d[:, None, 0] * c + d[:, None, 1] * s
        dy = -d[:, None, 0] * s + d[:, None, 1] * c
        hx, hy = self.box_half[None, :, 0], self.box_half[None, :, 1]
        # Minkowski sum of a box and a disc = two grown boxes + four corner circles.
        t = np.minimum(_ray_aabb(px, py, dx, dy, hx + r, hy), _ray_aabb(px, py, dx, dy, hx, hy + r))
        if r > 0.0:
            for sx in (-1.0, 1.0):
                for sy in (-1.0, 1.0):
                    t = np.minimum(t, _ray_circle(px - sx * hx, py - sy * hy, dx, dy, r))
        return t

    def _sweep_circles(self, p0: np.ndarray, d: np.ndarray, r: float) -> np.ndarray:
        if len(self.circle_center) == 0:
            return np.zeros((len(p0), 0))
        px = p0[:, None, 0] - self.circle_center[None, :, 0]
        py = p0[:, None, 1] - self.circle_center[None, :, 1]
        dx = np.broadcast_to(d[:, None, 0], px.shape)
        dy = np.broadcast_to(d[:, None, 1], px.shape)
        return _ray_circle(px, py, dx, dy, self.circle_radius[None] + r)

    def segment_clear(self, p0: np.ndarray, p1: np.ndarray, radius: float) -> bool:
        """True if a disc can travel p0 -> p1 without touching anything."""
        if self.disc_collides(p0, radius):
            return False
        t, _ = self.sweep(p0, p1, radius)
        return t >= 1.0

    def first_hits(self, p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Line-of-sight: for K segments, the fraction travelled before the first obstacle and its owner
        (-2 when the segment is unobstructed). Used for visibility tests."""
        return self.sweep_batch(p0, p1, 0.0)


def _ray_aabb(px, py, dx, dy, hx, hy) -> np.ndarray:
    """Entry parameter of rays p + t d into axis-aligned boxes |x| <= hx, |y| <= hy (inf if missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        dx_s = np.where(np.abs(dx) < _EPS, _EPS, dx)
        dy_s = np.where(np.abs(dy) < _EPS, _EPS, dy)
        tx1, tx2 = (-hx - px) / dx_s, (hx - px) / dx_s
        ty1, ty2 = (-hy - py) / dy_s, (hy - py) / dy_s
    t_enter = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
    t_exit = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    inside = (np.abs(px) < hx) & (np.abs(py) < hy)
    hit = (t_enter <= t_exit) & (t_exit >= 0.0)
    t = np.where(hit, np.maximum(t_enter, 0.0), np.inf)
    return np.where(inside, 0.0, t)


def _ray_circle(px, py, dx, dy, radius) -> np.ndarray:
    """Entry parameter of rays p + t d into circles of ``radius`` at the origin (inf if missed)."""
    a = dx * dx + dy * dy
    b = 2.0 * (px * dx + py * dy)
    c = px * px + py * py - radius * radius
    disc = b * b - 4.0 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * np.maximum(a, _EPS))
    t = np.where((disc >= 0.0) & (a > _EPS) & (t >= 0.0), t, np.inf)
    return np.where(c < 0.0, 0.0, t)


def densify_polyline(points: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` metres (at most) along a (N, 2) polyline, its vertices included."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return pts.copy()
    seg = np.diff(pts, axis=0)
    n = np.maximum(1, (np.linalg.norm(seg, axis=1) / step).astype(int))
    parts = [pts[i] + np.linspace(0, 1, k, endpoint=False)[:, None] * seg[i] for i, k in enumerate(n)]
    return np.vstack(parts + [pts[-1:]])


def clamp(x: float, limit: float) -> float:
    """``x`` clipped to [-limit, limit] (plain floats: np.clip costs microseconds per scalar)."""
    return -limit if x < -limit else (limit if x > limit else x)


def wrap_angle(a):
    """Wraps angles (scalar or array) to [-pi, pi]."""
    if isinstance(a, float):
        return math.atan2(math.sin(a), math.cos(a))
    out = np.arctan2(np.sin(a), np.cos(a))
    return float(out) if np.ndim(out) == 0 else out


def point_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd rule test of (P, 2) points against a (V, 2) polygon; returns (P,) bool."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64)
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0][None], poly[:, 1][None]
    x1, y1 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / (y1 - y0) + x0)
    return (cross.sum(axis=1) % 2) == 1
