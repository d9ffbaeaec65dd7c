"""Procedural apartments: rooms by binary space partition, an optional corridor, doorways on a
spanning tree of the room adjacency graph (plus extra loops), walls with door gaps, and furniture
placed by room type with clear zones in front of every door.

``generate_apartment(seed, domain, cfg)`` is a pure function of its arguments. A layout that fails
its checks (rooms unreachable from each other, a door blocked, a required piece of furniture that does
not fit) is resampled with the next attempt number of the same seed;
:func:`generate_apartment_with_stats` also returns how many attempts were rejected.
"""

from __future__ import annotations

import numpy as np

from aqf.errors import AQFError
from aqf.sim.configuration_sim import SceneConfig
from aqf.sim.domains import check_layout_seed, get_domain, sample_visual_params
from aqf.sim.geometry import Footprints
from aqf.sim.navmesh import NavGrid
from aqf.sim.objects import Part, SceneObject, Shape, build_object
from aqf.sim.scene import Doorway, Room, SceneSpec, build_footprints, shape_points

DOOR_HEIGHT = 2.1
PASSAGE_GAP = 0.75  # free gap kept between free-standing furniture (robot + clearance)

# (category, placement, required) per room kind; placement: wall | free | corner | by_table
ROOM_FURNITURE = {
    "kitchen": [
        ("fridge", "wall", True),
        ("cabinet", "wall", False),
        ("table", "free", False),
        ("chair", "by_table", False),
        ("chair", "by_table", False),
        ("plant", "corner", False),
    ],
    "living": [
        ("sofa", "wall", True),
        ("tv", "wall", True),
        ("table", "free", False),
        ("chair", "free", False),
        ("plant", "corner", False),
        ("cabinet", "wall", False),
    ],
    "bedroom": [
        ("bed", "wall", True),
        ("cabinet", "wall", False),
        ("plant", "corner", False),
        ("chair", "free", False),
        ("tv", "wall", False),
    ],
    "bathroom": [("toilet", "wall", True), ("cabinet", "wall", False), ("plant", "corner", False)],
    "study": [
        ("table", "wall", True),
        ("chair", "by_table", False),
        ("cabinet", "wall", False),
        ("plant", "corner", False),
        ("sofa", "wall", False),
    ],
    "corridor": [("plant", "corner", False), ("cabinet", "wall", False)],
}
ROOM_ORDER = ["living", "kitchen", "bedroom", "bathroom", "study", "bedroom", "study"]


class _Rejected(Exception):
    pass


def _r(x: float) -> float:
    return float(np.round(x, 2))


def split_rooms(rng: np.random.Generator, width: float, depth: float, cfg: SceneConfig) -> tuple[list, int | None]:
    """Rectangles (x0, y0, x1, y1) partitioning the apartment, and the corridor's index (or None)."""
    m = cfg.min_room_side
    cells: list[tuple[float, float, float, float]] = []
    corridor = None
    along_x = width >= depth
    long_side, short_side = (width, depth) if along_x else (depth, width)
    cw = cfg.corridor_width
    if rng.random() < cfg.corridor_prob and short_side >= m + cw:
        if short_side >= 2 * m + cw and rng.random() < 0.7:
            off = _r(rng.uniform(m, short_side - m - cw))
        else:
            off = 0.0 if rng.random() < 0.5 else _r(short_side - cw)
        strips = [(0.0, off), (off, off + cw), (off + cw, short_side)]
        for k, (a, b) in enumerate(strips):
            if b - a < 1e-6:
                continue
            rect = (0.0, a, long_side, b) if along_x else (a, 0.0, b, long_side)
            if k == 1:
                corridor = len(cells)
            cells.append(rect)
    else:
        cells.append((0.0, 0.0, width, depth))
    target = int(rng.integers(3, cfg.max_rooms + 1))
    while len(cells) < target:
        cand = [i for i, c in enumerate(cells) if i != corridor and max(c[2] - c[0], c[3] - c[1]) >= 2 * m]
        if not cand:
            break
        i = max(cand, key=lambda k: (cells[k][2] - cells[k][0]) * (cells[k][3] - cells[k][1]))
        x0, y0, x1, y1 = cells[i]
        if x1 - x0 >= y1 - y0:
            s = _r(rng.uniform(x0 + m, x1 - m))
            a, b = (x0, y0, s, y1), (s, y0, x1, y1)
        else:
            s = _r(rng.uniform(y0 + m, y1 - m))
            a, b = (x0, y0, x1, s), (x0, s, x1, y1)
        cells[i] = a
        cells.append(b)
    return cells, corridor


def _shared_edge(a, b, tol=1e-6):
    """(axis, coord, lo, hi) of the wall shared by rectangles a and b, or None."""
    for p, q in ((a, b), (b, a)):
        if abs(p[2] - q[0]) < tol:  # p's east side = q's west side: wall runs along y
            lo, hi = max(p[1], q[1]), min(p[3], q[3])
            if hi > lo:
                return ("y", p[2], lo, hi)
        if abs(p[3] - q[1]) < tol:  # p's north side = q's south side: wall runs along x
            lo, hi = max(p[0], q[0]), min(p[2], q[2])
            if hi > lo:
                return ("x", p[3], lo, hi)
    return None


def place_doors(rng, rects, corridor, cfg: SceneConfig) -> list[Doorway]:
    wmax = cfg.door_width_range[1]
    edges = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            e = _shared_edge(rects[i], rects[j])
            if e and e[3] - e[2] >= wmax + 0.8:
                edges.append((i, j, e))
    order = rng.permutation(len(edges))
    edges = [edges[k] for k in order]
    edges.sort(key=lambda e: 0 if corridor in (e[0], e[1]) else 1)  # rooms open onto the corridor
    parent = list(range(len(rects)))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    chosen = []
    for i, j, e in edges:
        if find(i) != find(j):
            parent[find(i)] = find(j)
            chosen.append((i, j, e))
        elif rng.random() < cfg.extra_door_prob:
            chosen.append((i, j, e))
    if len({find(i) for i in range(len(rects))}) != 1:
        raise _Rejected("rooms are not all connected")
    doors = []
    for i, j, (axis, coord, lo, hi) in chosen:
        w = _r(rng.uniform(*cfg.door_width_range))
        c = _r(rng.uniform(lo + 0.4 + w / 2, hi - 0.4 - w / 2))
        center = (c, coord) if axis == "x" else (coord, c)
        doors.append(Doorway(len(doors), center, axis, w, (i, j)))
    return doors


def build_walls(rects, doors: list[Doorway], t: float) -> list[Shape]:
    """Wall boxes along every room side, merged per line, with door gaps cut out."""
    lines: dict[tuple[str, float], list[list[float]]] = {}
    for x0, y0, x1, y1 in rects:
        for axis, coord, a, b in (("x", y0, x0, x1), ("x", y1, x0, x1), ("y", x0, y0, y1), ("y", x1, y0, y1)):
            lines.setdefault((axis, round(coord, 6)), []).append([a, b])
    walls = []
    for (axis, coord), ivs in sorted(lines.items()):
        ivs.sort()
        merged = [ivs[0][:]]
        for a, b in ivs[1:]:
            if a <= merged[-1][1] + 1e-6:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        gaps = sorted(
            (d.center[0] if axis == "x" else d.center[1], d.width)
            for d in doors
            if d.axis == axis and abs((d.center[1] if axis == "x" else d.center[0]) - coord) < 1e-6
        )
        for a, b in merged:
            pieces, cur = [], [a - t / 2, True]
            for g, w in gaps:
                if a < g < b:
                    pieces.append((cur[0], g - w / 2))
                    cur = [g + w / 2, False]
            pieces.append((cur[0], b + t / 2))
            for p0, p1 in pieces:
                if p1 - p0 < 1e-3:
                    continue
                mid, half = (p0 + p1) / 2, (p1 - p0) / 2
                if axis == "x":
                    walls.append(Shape("box", (mid, coord), (half, t / 2)))
                else:
                    walls.append(Shape("box", (coord, mid), (t / 2, half)))
    return walls


def make_door(index: int, door: Doorway, rng, variant: int, rgb, t: float, wall_height: float) -> SceneObject:
    """A door object: frame (two jambs and a lintel) in the gap and an open leaf swung into a room."""
    w = door.width
    yaw = 0.0 if door.axis == "y" else np.pi / 2  # local +x crosses the wall
    frame = tuple(float(v) for v in np.clip(np.asarray(rgb) * 0.9, 0, 1))
    jamb_hx, jamb_hy = t / 2 + 0.015, 0.04
    parts = [
        Part("box", (0.0, s * (w / 2 - jamb_hy), DOOR_HEIGHT / 2), (jamb_hx, jamb_hy, DOOR_HEIGHT / 2), (*frame, 1.0))
        for s in (-1, 1)
    ]
    parts.append(
        Part(
            "box",
            (0.0, 0.0, (DOOR_HEIGHT + wall_height) / 2),
            (t / 2, w / 2, (wall_height - DOOR_HEIGHT) / 2),
            (1, 1, 1, 1),
            material="wall",
        )
    )
    parts.append(Part("box", (0.0, 0.0, DOOR_HEIGHT + 0.03), (jamb_hx, w / 2, 0.03), (*frame, 1.0)))
    side = 1.0 if rng.random() < 0.5 else -1.0  # which room the leaf opens into
    hinge = 1.0 if rng.random() < 0.5 else -1.0
    leaf_len = w - 2 * jamb_hy - 0.02
    leaf_thick = 0.02 if variant in (0, 2) else 0.03
    leaf = Part(
        "box",
        (side * (jamb_hx + leaf_len / 2), hinge * (w / 2 - 2 * jamb_hy - leaf_thick), DOOR_HEIGHT / 2 - 0.02),
        (leaf_len / 2, leaf_thick, DOOR_HEIGHT / 2 - 0.03),
        (*[float(v) for v in rgb], 1.0),
    )
    parts.append(leaf)
    if variant in (1, 3):
        parts.append(
            Part("box", (leaf.pos[0], leaf.pos[1], 1.0), (0.06, leaf_thick + 0.02, 0.015), (0.8, 0.75, 0.4, 1.0))
        )
    footprint = [Shape("box", (p.pos[0], p.pos[1]), (p.size[0], p.size[1])) for p in (parts[0], parts[1], leaf)]
    return SceneObject(
        index=index,
        category="door",
        variant=variant,
        color="",
        center=door.center,
        yaw=yaw,
        size=(2 * jamb_hx, w, DOOR_HEIGHT),
        parts=parts,
        footprint=footprint,
        room=door.rooms[0],
    )


def assign_room_kinds(rng, rects, corridor) -> list[str]:
    order = sorted(
        (i for i in range(len(rects)) if i != corridor),
        key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]),
    )
    kinds = ["corridor"] * len(rects)
    names = list(ROOM_ORDER)
    # The smallest room is the bathroom when there are at least four rooms.
    if len(order) >= 4:
        kinds[order[-1]] = "bathroom"
        order = order[:-1]
        names.remove("bathroom")
    for rank, i in enumerate(order):
        kinds[i] = names[rank] if rank < len(names) else "study"
    return kinds


class _Placer:
    """Rejection-samples furniture footprints inside a room, away from walls, doors and each other."""

    def __init__(self, walls: list[Shape], door_objs: list[SceneObject], doors: list[Doorway], t: float):
        self.t = t
        self.static = build_footprints(walls, door_objs)
        zones = []
        for d in doors:
            along, depth = d.width / 2 + 0.35, 1.1
            if d.axis == "x":
                zones.append(Shape("box", d.center, (along, depth)))
            else:
                zones.append(Shape("box", d.center, (depth, along)))
        self.zones = build_footprints(zones, [])
        self.placed: list[SceneObject] = []
        self._near: dict[int, tuple[Footprints, Footprints]] = {}
        self._placed_key: tuple | None = None
        self._placed_fp = build_footprints([], [])
        self._placed_owner = np.zeros(0, dtype=np.int64)

    def _room_obstacles(self, room: Room) -> tuple[Footprints, Footprints, Footprints]:
        """(walls and doors, door zones, furniture placed so far) near ``room``; the first two cached."""
        if room.index not in self._near:
            self._near[room.index] = (self.static.near(room.lo, room.hi, 0.2), self.zones.near(room.lo, room.hi, 0.2))
        key = (room.index, len(self.placed))
        if self._placed_key != key:
            self._placed_fp = build_footprints([], [o for o in self.placed if o.room == room.index])
            self._placed_owner = self._placed_fp.owners()
            self._placed_key = key
        return (*self._near[room.index], self._placed_fp)

    def fits(self, obj: SceneObject, room: Room, gap_objects: float, allow_touch: SceneObject | None = None) -> bool:
        shapes = obj.world_shapes()
        lo = np.asarray(room.lo) + self.t / 2 + 0.01
        hi = np.asarray(room.hi) - self.t / 2 - 0.01
        for sh in shapes:  # cheap bounding test before sampling points
            ext = sh.radius if sh.kind == "circle" else float(np.hypot(*sh.half))
            if (
                sh.center[0] + ext < lo[0]
                or sh.center[0] - ext > hi[0]
                or sh.center[1] + ext < lo[1]
                or sh.center[1] - ext > hi[1]
            ):
                return False
        pts = np.vstack([shape_points(s, step=0.08) for s in shapes])
        if (pts < lo).any() or (pts > hi).any():
            return False
        static, zones, placed = self._room_obstacles(room)
        if (static.distance(pts) < 0.01).any() or (zones.distance(pts) < 0.0).any():
            return False
        if placed.n_shapes:
            d = placed.shape_distances(pts).min(axis=0)
            need = np.where(self._placed_owner == (allow_touch.index if allow_touch else -9), 0.02, gap_objects)
            if (d < need).any():
                return False
        return True


def _try_place(
    rng,
    placer: _Placer,
    category: str,
    mode: str,
    room: Room,
    index: int,
    variant: int,
    color: tuple[str, tuple],
    t: float,
) -> SceneObject | None:
    tables = [o for o in placer.placed if o.category == "table" and o.room == room.index]
    if mode == "by_table" and not tables:
        mode = "free"
    parts, fp, size = build_object(category, variant, color[1], rng)  # one instance, many positions
    for _ in range(25):
        obj = SceneObject(
            index=index,
            category=category,
            variant=variant,
            color=color[0],
            center=(0.0, 0.0),
            yaw=0.0,
            size=size,
            parts=parts,
            footprint=fp,
            room=room.index,
        )
        sh = fp[0]
        back = -(sh.center[0] - (sh.half[0] if sh.kind == "box" else sh.radius))  # origin to back face
        half_w = sh.half[1] if sh.kind == "box" else sh.radius
        (x0, y0), (x1, y1) = room.lo, room.hi
        inner = t / 2 + 0.03
        gap = PASSAGE_GAP
        touch = None
        if mode in ("wall", "corner"):
            side = int(rng.integers(4))
            yaw = [0.0, np.pi, np.pi / 2, -np.pi / 2][side]
            if side in (0, 1):  # west / east wall, object faces +x / -x
                normal = x0 + inner + back if side == 0 else x1 - inner - back
                lo_a, hi_a = y0 + inner + half_w, y1 - inner - half_w
            else:  # south / north wall, faces +y / -y
                normal = y0 + inner + back if side == 2 else y1 - inner - back
                lo_a, hi_a = x0 + inner + half_w, x1 - inner - half_w
            if lo_a > hi_a:
                continue
            if mode == "corner":
                along = lo_a if rng.random() < 0.5 else hi_a
            else:
                along = rng.uniform(lo_a, hi_a)
            x, y = (normal, along) if side in (0, 1) else (along, normal)
        elif mode == "by_table":
            table = tables[int(rng.integers(len(tables)))]
            ang = rng.uniform(0, 2 * np.pi)
            tx, ty = table.size[0] / 2, table.size[1] / 2
            reach = max(tx, ty) * 0.9 + 0.2
            x = table.center[0] + np.cos(ang) * reach
            y = table.center[1] + np.sin(ang) * reach
            yaw = float(np.arctan2(table.center[1] - y, table.center[0] - x))
            gap, touch = 0.05, table
        else:
            x = rng.uniform(x0 + 1.0, x1 - 1.0) if x1 - x0 > 2.0 else (x0 + x1) / 2
            y = rng.uniform(y0 + 1.0, y1 - 1.0) if y1 - y0 > 2.0 else (y0 + y1) / 2
            yaw = (
                float(rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]))
                if category != "chair"
                else rng.uniform(-np.pi, np.pi)
            )
        obj.center, obj.yaw = (float(x), float(y)), float(yaw)
        if placer.fits(obj, room, gap, allow_touch=touch):
            return obj
    return None


def generate_apartment(
    seed: int, domain: str, cfg: SceneConfig, robot_radius: float = 0.18, clearance: float = 0.12
) -> SceneSpec:
    """A furnished apartment; pure function of (seed, domain, cfg). Raises AQFError if every attempt fails."""
    return generate_apartment_with_stats(seed, domain, cfg, robot_radius, clearance)[0]


def generate_apartment_with_stats(
    seed: int, domain: str, cfg: SceneConfig, robot_radius: float = 0.18, clearance: float = 0.12
) -> tuple[SceneSpec, int]:
    check_layout_seed(domain, seed)
    for attempt in range(cfg.max_attempts):
        rng = np.random.default_rng([int(seed), attempt, 104729])
        try:
            return _generate(rng, seed, domain, cfg, robot_radius, clearance), attempt
        except _Rejected:
            continue
    raise AQFError(
        f"no valid apartment for seed {seed} after {cfg.max_attempts} attempts; "
        f"loosen sim.scene (e.g. min_room_side) or raise sim.scene.max_attempts"
    )


def _generate(rng, seed, domain, cfg: SceneConfig, robot_radius: float, clearance: float) -> SceneSpec:
    spec = get_domain(domain)
    width = _r(rng.uniform(*cfg.width_range))
    depth = _r(rng.uniform(*cfg.depth_range))
    rects, corridor = split_rooms(rng, width, depth, cfg)
    doors = place_doors(rng, rects, corridor, cfg)
    kinds = assign_room_kinds(rng, rects, corridor)
    rooms = [Room(i, kinds[i], (r[0], r[1]), (r[2], r[3])) for i, r in enumerate(rects)]
    t = cfg.wall_thickness
    walls = build_walls(rects, doors, t)
    palette = spec.palette
    objects: list[SceneObject] = []
    for d in doors:
        variant = int(rng.choice(spec.object_variants))
        col = palette[int(rng.integers(len(palette)))]
        obj = make_door(len(objects), d, rng, variant, col[1], t, cfg.wall_height)
        obj.color = col[0]
        d.object_index = obj.index
        objects.append(obj)
    placer = _Placer(walls, list(objects), doors, t)
    lo_n, hi_n = cfg.furniture_per_room
    for room in rooms:
        plan = ROOM_FURNITURE[room.kind]
        required = [p for p in plan if p[2]]
        optional = [p for p in plan if not p[2]]
        n_opt = max(0, int(rng.integers(lo_n, hi_n + 1)) - len(required))
        picks = required + [optional[k] for k in sorted(rng.permutation(len(optional))[:n_opt])]
        for category, mode, req in picks:
            variant = int(rng.choice(spec.object_variants))
            col = palette[int(rng.integers(len(palette)))]
            obj = _try_place(rng, placer, category, mode, room, len(objects), variant, col, t)
            if obj is None:
                if req:
                    raise _Rejected(f"no room for the required {category} in the {room.kind}")
                continue
            objects.append(obj)
            placer.placed.append(obj)
    visual = sample_visual_params(domain, seed, len(rooms))
    scene = SceneSpec(
        name=f"apartment-{domain}-{seed}",
        kind="apartment",
        domain=domain,
        seed=int(seed),
        lo=(0.0, 0.0),
        hi=(width, depth),
        wall_height=cfg.wall_height,
        rooms=rooms,
        doors=doors,
        walls=walls,
        objects=objects,
        visual=visual,
    )
    _check_connected(scene, robot_radius, clearance)
    return scene


def _check_connected(scene: SceneSpec, robot_radius: float, clearance: float) -> None:
    """Every doorway and every room must be reachable by the planner from every other."""
    grid = NavGrid(scene.footprints(), scene.lo, scene.hi, 0.1, robot_radius, clearance)
    comp = grid.components()
    labels = set()
    for d in scene.doors:
        cell = grid.cell_of(d.center)
        if comp[cell] < 0:
            raise _Rejected(f"doorway {d.index} is blocked")
        labels.add(int(comp[cell]))
    if len(labels) > 1:
        raise _Rejected("doorways fall into separate free regions")
    label = labels.pop() if labels else None
    for room in scene.rooms:
        cells = [grid.cell_of(p) for p in _room_samples(room)]
        if label is not None and not any(comp[c] == label for c in cells):
            raise _Rejected(f"room {room.index} is cut off")


def _room_samples(room: Room) -> list[np.ndarray]:
    lo, hi = np.asarray(room.lo), np.asarray(room.hi)
    xs = np.linspace(lo[0] + 0.4, hi[0] - 0.4, 6)
    ys = np.linspace(lo[1] + 0.4, hi[1] - 0.4, 6)
    return [np.array([x, y]) for x in xs for y in ys]


__all__ = ["generate_apartment", "generate_apartment_with_stats"]
