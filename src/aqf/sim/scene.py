"""The scene description shared by every simulator part: rooms, doorways, walls, objects, look.

A :class:`SceneSpec` is plain data and a pure function of (generator, seed, config, domain); MuJoCo
models, occupancy grids and top-down maps are all derived from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aqf.sim.domains import VisualParams
from aqf.sim.geometry import Footprints
from aqf.sim.objects import SceneObject, Shape


@dataclass
class Room:
    index: int
    kind: str  # living | kitchen | bedroom | bathroom | study | corridor | hall
    lo: tuple[float, float]
    hi: tuple[float, float]

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.lo) + np.asarray(self.hi)) / 2

    def contains(self, xy, margin: float = 0.0) -> bool:
        x, y = float(xy[0]), float(xy[1])
        return self.lo[0] + margin <= x <= self.hi[0] - margin and self.lo[1] + margin <= y <= self.hi[1] - margin


@dataclass
class Doorway:
    """An opening in a wall. ``axis`` is the direction the wall runs ("x" or "y")."""

    index: int
    center: tuple[float, float]
    axis: str
    width: float
    rooms: tuple[int, int]
    object_index: int = -1  # the "door" SceneObject filling it


@dataclass
class SceneSpec:
    name: str
    kind: str  # "apartment" | "probe"
    domain: str
    seed: int
    lo: tuple[float, float]
    hi: tuple[float, float]
    wall_height: float
    rooms: list[Room]
    doors: list[Doorway]
    walls: list[Shape]  # world boxes, owner -1
    objects: list[SceneObject]
    visual: VisualParams
    regions: dict[str, list[list[float]]] = field(default_factory=dict)  # named polygons (probes)
    forbidden: list[list[list[float]]] = field(default_factory=list)  # polygons (probes)
    views: list[tuple[float, float, float]] = field(default_factory=list)  # (x, y, yaw) probe views
    _fp: Footprints | None = field(default=None, repr=False, compare=False)

    def footprints(self) -> Footprints:
        """All solid shapes of the scene as one vectorised collision structure (cached)."""
        if self._fp is None:
            self._fp = build_footprints(self.walls, self.objects)
        return self._fp

    def objects_of(self, category: str) -> list[SceneObject]:
        return [o for o in self.objects if o.category == category]

    def categories(self) -> list[str]:
        return sorted({o.category for o in self.objects})

    def room_at(self, xy) -> Room | None:
        for r in self.rooms:
            if r.contains(xy):
                return r
        return None

    def geom_signature(self) -> tuple:
        """Hashable summary of the geometry (equality of two generations)."""
        objs = tuple(
            (o.category, o.variant, round(o.center[0], 6), round(o.center[1], 6), round(o.yaw, 6)) for o in self.objects
        )
        walls = tuple(
            (round(w.center[0], 6), round(w.center[1], 6), round(w.half[0], 6), round(w.half[1], 6)) for w in self.walls
        )
        return (self.lo, self.hi, walls, objs)


def build_footprints(walls: list[Shape], objects: list[SceneObject]) -> Footprints:
    boxes, circles = [], []
    for w in walls:
        boxes.append((w.center, w.half, w.yaw, -1))
    for o in objects:
        for sh in o.world_shapes():
            if sh.kind == "box":
                boxes.append((sh.center, sh.half, sh.yaw, o.index))
            else:
                circles.append((sh.center, sh.radius, o.index))
    return Footprints(
        box_center=[b[0] for b in boxes],
        box_half=[b[1] for b in boxes],
        box_yaw=[b[2] for b in boxes],
        box_owner=[b[3] for b in boxes],
        circle_center=[c[0] for c in circles],
        circle_radius=[c[1] for c in circles],
        circle_owner=[c[2] for c in circles],
    )


def shape_points(shape: Shape, step: float = 0.05) -> np.ndarray:
    """Points covering a world-frame shape (interior and boundary), for placement tests."""
    if shape.kind == "circle":
        r = shape.radius
        n = max(2, int(np.ceil(2 * r / step)) + 1)
        g = np.linspace(-r, r, n)
        gx, gy = np.meshgrid(g, g)
        pts = np.stack([gx.ravel(), gy.ravel()], 1)
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= r + 1e-9]
        ring = np.linspace(0, 2 * np.pi, max(8, int(2 * np.pi * r / step)), endpoint=False)
        pts = np.vstack([pts, r * np.stack([np.cos(ring), np.sin(ring)], 1)])
        return pts + np.asarray(shape.center)[None]
    hx, hy = shape.half
    nx, ny = max(2, int(np.ceil(2 * hx / step)) + 1), max(2, int(np.ceil(2 * hy / step)) + 1)
    gx, gy = np.meshgrid(np.linspace(-hx, hx, nx), np.linspace(-hy, hy, ny))
    c, s = np.cos(shape.yaw), np.sin(shape.yaw)
    x, y = gx.ravel(), gy.ravel()
    return np.stack([shape.center[0] + c * x - s * y, shape.center[1] + s * x + c * y], 1)
