"""Probe scenes for the fixed-instruction tests (paper Sec. 4.3): hand-shaped, seeded, per domain.

* ``bifurcation`` — a corridor ending in a T: a left and a right branch, with a curved wall in the
  right-front corner. Regions ``left_branch`` / ``right_branch`` say which side a trajectory took.
* ``object_grounding`` — a room with 3-4 objects of distinct categories ahead of the robot; each
  object has an endpoint region ``endpoint_{index}_{category}`` in front of it.
* ``hallway`` — a long straight hallway for motion templates; region ``ahead``.

Every probe carries ``forbidden`` polygons (walls and object footprints grown by the robot radius):
a trajectory entering one counts as a collision in probe scoring. ``views`` lists start poses.
"""

from __future__ import annotations

import numpy as np

from aqf.errors import check_choice
from aqf.sim.domains import get_domain, sample_visual_params
from aqf.sim.objects import SceneObject, Shape, build_object
from aqf.sim.scene import Room, SceneSpec

PROBES = ("bifurcation", "object_grounding", "hallway")
WALL_T = 0.1


def check_probe(name: str) -> str:
    return check_choice("probe scene", name, PROBES)


def _segment_wall(a, b, t: float = WALL_T) -> Shape:
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    return Shape(
        "box", tuple((a + b) / 2), (float(np.linalg.norm(d) / 2 + t / 2), t / 2), yaw=float(np.arctan2(d[1], d[0]))
    )


def _polyline(points) -> list[Shape]:
    return [_segment_wall(points[i], points[i + 1]) for i in range(len(points) - 1)]


def _box_polygon(center, half, yaw, grow: float) -> list[list[float]]:
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = half[0] + grow, half[1] + grow
    corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    return [[float(center[0] + c * x - s * y), float(center[1] + s * x + c * y)] for x, y in corners]


def _circle_polygon(center, r, n=16) -> list[list[float]]:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return [[float(center[0] + r * np.cos(t)), float(center[1] + r * np.sin(t))] for t in a]


def _forbidden(walls: list[Shape], objects: list[SceneObject], grow: float) -> list[list[list[float]]]:
    polys = [_box_polygon(w.center, w.half, w.yaw, grow) for w in walls]
    for o in objects:
        for sh in o.world_shapes():
            polys.append(
                _box_polygon(sh.center, sh.half, sh.yaw, grow)
                if sh.kind == "box"
                else _circle_polygon(sh.center, sh.radius + grow)
            )
    return polys


def _rect(x0, y0, x1, y1) -> list[list[float]]:
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def build_probe(
    name: str, domain: str, seed: int, robot_radius: float = 0.18, n_views: int = 4, wall_height: float = 2.5
) -> SceneSpec:
    """A probe scene; pure function of (name, domain, seed)."""
    check_probe(name)
    spec = get_domain(domain)
    rng = np.random.default_rng([int(seed), PROBES.index(name), spec.layout_parity, 271828])
    objects: list[SceneObject] = []
    regions: dict[str, list[list[float]]] = {}
    views = []
    if name == "bifurcation":
        w = rng.uniform(1.8, 2.2) / 2  # stem half width
        L = rng.uniform(4.0, 5.0)  # stem length
        jw = rng.uniform(1.9, 2.3)  # junction depth (x)
        arm = rng.uniform(4.0, 5.0)  # branch length
        x1, x2 = L, L + jw
        r = rng.uniform(0.9, 1.3)  # curved wall radius, right-front corner
        arc_c = np.array([x2, -w])
        arc = [arc_c + r * np.array([np.cos(t), np.sin(t)]) for t in np.linspace(np.pi / 2, np.pi, 7)]
        walls = _polyline(
            [(0, w), (x1, w), (x1, w + arm), (x2, w + arm), (x2, -w - arm), (x1, -w - arm), (x1, -w), (0, -w), (0, w)]
        )
        walls += _polyline(arc)
        lo, hi = (0.0, -w - arm), (x2, w + arm)
        rooms = [Room(0, "corridor", (0.0, -w), (x1, w)), Room(1, "hall", (x1, -w - arm), (x2, w + arm))]
        regions = {"left_branch": _rect(x1, w + 0.2, x2, w + arm), "right_branch": _rect(x1, -w - arm, x2, -w - 0.2)}
        for _ in range(n_views):
            views.append(
                (float(rng.uniform(0.8, L - 1.6)), float(rng.uniform(-0.25, 0.25)), float(rng.uniform(-0.15, 0.15)))
            )
    elif name == "object_grounding":
        W, D = rng.uniform(6.5, 8.0), rng.uniform(6.0, 7.5)
        walls = _polyline([(0, -D / 2), (W, -D / 2), (W, D / 2), (0, D / 2), (0, -D / 2)])
        lo, hi = (0.0, -D / 2), (W, D / 2)
        rooms = [Room(0, "living", lo, hi)]
        cats = ["chair", "table", "plant", "cabinet", "sofa", "tv", "fridge", "toilet"]
        chosen = [cats[i] for i in rng.permutation(len(cats))[: int(rng.integers(3, 5))]]
        ys = np.linspace(-D / 2 + 1.2, D / 2 - 1.2, len(chosen))
        for k, (cat, y) in enumerate(zip(chosen, ys)):
            variant = int(rng.choice(spec.object_variants))
            col = spec.palette[int(rng.integers(len(spec.palette)))]
            parts, fp, size = build_object(cat, variant, col[1], rng)
            x = (
                W - 0.15 - (fp[0].center[0] + (fp[0].half[0] if fp[0].kind == "box" else fp[0].radius))
                if cat in ("fridge", "cabinet", "tv", "sofa", "toilet")
                else rng.uniform(W - 2.2, W - 1.4)
            )
            obj = SceneObject(
                index=k,
                category=cat,
                variant=variant,
                color=col[0],
                center=(float(x), float(y)),
                yaw=np.pi if cat != "table" else 0.0,
                size=size,
                parts=parts,
                footprint=fp,
                room=0,
            )
            # face the robot's side (-x) so the front is visible
            obj.yaw = float(np.pi)
            objects.append(obj)
            front = float(x) - size[0] / 2 - robot_radius - 0.1
            regions[f"endpoint_{k}_{cat}"] = _rect(front - 1.0, y - size[1] / 2 - 0.2, front, y + size[1] / 2 + 0.2)
        for _ in range(n_views):
            views.append((float(rng.uniform(0.8, 1.6)), float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.2, 0.2))))
    else:  # hallway
        w = rng.uniform(1.6, 2.0) / 2
        L = rng.uniform(10.0, 13.0)
        walls = _polyline([(0, -w), (L, -w), (L, w), (0, w), (0, -w)])
        lo, hi = (0.0, -w), (L, w)
        rooms = [Room(0, "corridor", lo, hi)]
        regions = {"ahead": _rect(3.0, -w + 0.1, L - 0.2, w - 0.1)}
        for _ in range(n_views):
            views.append((float(rng.uniform(0.6, 2.5)), float(rng.uniform(-0.2, 0.2)), float(rng.uniform(-0.1, 0.1))))
    visual = sample_visual_params(domain, int(seed) * 2 + spec.layout_parity, len(rooms))
    return SceneSpec(
        name=f"probe-{name}-{domain}-{seed}",
        kind="probe",
        domain=domain,
        seed=int(seed),
        lo=(float(lo[0]), float(lo[1])),
        hi=(float(hi[0]), float(hi[1])),
        wall_height=wall_height,
        rooms=rooms,
        doors=[],
        walls=walls,
        objects=objects,
        visual=visual,
        regions=regions,
        forbidden=_forbidden(walls, objects, robot_radius),
        views=views,
    )
