"""Scene objects: categories, their shape variants (instances), visual parts and collision footprints.

An object lives in its own frame: origin on the floor at the footprint centre, +x its front. Parts are
what MuJoCo draws; ``footprint`` shapes are what the robot collides with (the plan-view extent of
every part that reaches below the robot's height). Variants 0-1 appear in the ``train`` domain and
2-3 only in ``shifted`` (unseen object instances).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aqf.errors import ConfigError, check_choice

CATEGORIES = ("chair", "table", "fridge", "sofa", "bed", "tv", "toilet", "plant", "cabinet", "door")
N_VARIANTS = 4


def check_category(name: str) -> str:
    return check_choice("object category", name, CATEGORIES)


@dataclass
class Part:
    """A drawn primitive in object coordinates. ``size``: half extents (box), (radius, half height)
    (cylinder) or radii (ellipsoid); ``pos`` is the part centre."""

    kind: str  # "box" | "cylinder" | "ellipsoid"
    pos: tuple[float, float, float]
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    yaw: float = 0.0
    material: str = ""  # a named scene material (e.g. the wall's) overrides rgba


@dataclass
class Shape:
    """A collision footprint in object coordinates: oriented box (half extents) or circle (radius)."""

    kind: str  # "box" | "circle"
    center: tuple[float, float]
    half: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    yaw: float = 0.0


@dataclass
class SceneObject:
    index: int
    category: str
    variant: int
    color: str
    center: tuple[float, float]
    yaw: float
    size: tuple[float, float, float]  # plan extent along local x, y and height
    parts: list[Part] = field(default_factory=list)
    footprint: list[Shape] = field(default_factory=list)
    room: int = -1

    def world_shapes(self) -> list[Shape]:
        """Footprint shapes in world coordinates."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        out = []
        for sh in self.footprint:
            x = self.center[0] + c * sh.center[0] - s * sh.center[1]
            y = self.center[1] + s * sh.center[0] + c * sh.center[1]
            out.append(Shape(sh.kind, (float(x), float(y)), sh.half, sh.radius, float(self.yaw + sh.yaw)))
        return out

    def to_world(self, local_xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        p = np.asarray(local_xy, dtype=np.float64).reshape(-1, 2)
        return np.stack(
            [self.center[0] + c * p[:, 0] - s * p[:, 1], self.center[1] + s * p[:, 0] + c * p[:, 1]], axis=1
        )


def _rgba(rgb, a: float = 1.0) -> tuple[float, float, float, float]:
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), a)


def _shade(rgb, k: float) -> tuple[float, float, float]:
    return tuple(min(1.0, max(0.0, float(v) * k)) for v in rgb)


def _box(x, y, z, hx, hy, hz, rgb, yaw=0.0) -> Part:
    return Part("box", (x, y, z), (hx, hy, hz), _rgba(rgb), yaw)


def _legs(hx, hy, h, r, rgb, inset=0.04) -> list[Part]:
    return [
        Part("cylinder", (sx * (hx - inset), sy * (hy - inset), h / 2), (r, h / 2), _rgba(rgb))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]


def _bbox_footprint(parts: list[Part]) -> tuple[list[Shape], tuple[float, float]]:
    """One box covering all parts in plan view; returns shapes and the (x, y) extent."""
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for p in parts:
        if p.kind == "box":
            c, s = abs(np.cos(p.yaw)), abs(np.sin(p.yaw))
            ext = np.array([c * p.size[0] + s * p.size[1], s * p.size[0] + c * p.size[1]])
        else:
            ext = np.array([p.size[0], p.size[1] if p.kind == "ellipsoid" else p.size[0]])
        lo = np.minimum(lo, np.array(p.pos[:2]) - ext)
        hi = np.maximum(hi, np.array(p.pos[:2]) + ext)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    return [Shape("box", (float(centre[0]), float(centre[1])), (float(half[0]), float(half[1])))], (
        float(2 * half[0]),
        float(2 * half[1]),
    )


def build_object(category: str, variant: int, rgb, rng: np.random.Generator) -> tuple[list[Part], list[Shape], tuple]:
    """Parts, footprint and (sx, sy, height) of one object instance, randomised within its variant."""
    check_category(category)
    if not 0 <= variant < N_VARIANTS:
        raise ConfigError(f"object variant must be in [0, {N_VARIANTS - 1}], got {variant}")
    u = rng.uniform
    dark = _shade(rgb, 0.6)
    parts: list[Part]
    round_fp = None
    if category == "chair":
        hx, hy, seat = u(0.2, 0.25), u(0.2, 0.25), u(0.42, 0.48)
        back_h = u(0.35, 0.5) if variant != 3 else u(0.6, 0.8)
        parts = [_box(0, 0, seat, hx, hy, 0.03, rgb), _box(-hx + 0.03, 0, seat + back_h / 2, 0.03, hy, back_h / 2, rgb)]
        if variant in (0, 3):
            parts += _legs(hx, hy, seat, 0.02, dark)
        elif variant == 1:  # upholstered armchair: solid base and arms
            parts += [
                _box(0, 0, seat / 2, hx, hy, seat / 2, dark),
                _box(0, hy - 0.03, seat + 0.12, hx, 0.03, 0.12, rgb),
                _box(0, -hy + 0.03, seat + 0.12, hx, 0.03, 0.12, rgb),
            ]
        else:  # office chair: pedestal and round base
            parts += [
                Part("cylinder", (0, 0, seat / 2), (0.03, seat / 2), _rgba(dark)),
                Part("cylinder", (0, 0, 0.03), (hx, 0.03), _rgba(dark)),
            ]
    elif category == "table":
        h = u(0.72, 0.78)
        if variant in (0, 2):
            hx, hy = u(0.55, 0.9), u(0.38, 0.5)
            parts = [_box(0, 0, h - 0.02, hx, hy, 0.02, rgb)]
            parts += (
                _legs(hx, hy, h - 0.04, 0.03, dark)
                if variant == 0
                else [
                    _box(sx * (hx - 0.05), 0, (h - 0.04) / 2, 0.03, hy - 0.05, (h - 0.04) / 2, dark) for sx in (-1, 1)
                ]
            )
        else:  # round table on a pedestal
            r = u(0.4, 0.6) if variant == 1 else u(0.35, 0.45)
            parts = [
                Part("cylinder", (0, 0, h - 0.02), (r, 0.02), _rgba(rgb)),
                Part("cylinder", (0, 0, (h - 0.04) / 2), (0.05, (h - 0.04) / 2), _rgba(dark)),
                Part("cylinder", (0, 0, 0.02), (r * 0.5, 0.02), _rgba(dark)),
            ]
            round_fp = r
    elif category == "fridge":
        hx, hy, h = u(0.32, 0.38), u(0.3, 0.4), (u(1.7, 1.9) if variant != 3 else u(1.3, 1.5))
        parts = [_box(0, 0, h / 2, hx, hy, h / 2, rgb)]
        split = h * (0.65 if variant in (0, 2) else 0.35)
        parts.append(_box(hx + 0.003, 0, split, 0.004, hy, 0.006, dark))  # door seam
        if variant == 2:  # french doors: vertical seam and two handles
            parts.append(_box(hx + 0.003, 0, split / 2, 0.004, 0.006, split / 2, dark))
            parts += [_box(hx + 0.02, sy * 0.05, split * 0.55, 0.015, 0.012, 0.25, dark) for sy in (-1, 1)]
        else:
            parts.append(
                _box(hx + 0.02, hy - 0.06, split + 0.3 if variant != 1 else split - 0.3, 0.015, 0.012, 0.2, dark)
            )
    elif category == "sofa":
        hx, hy, seat = u(0.42, 0.5), u(0.85, 1.2), u(0.42, 0.48)
        arm = 0.1 if variant != 2 else 0.05
        parts = [_box(0, 0, seat / 2, hx, hy, seat / 2, rgb), _box(-hx + 0.1, 0, seat + 0.22, 0.1, hy, 0.22, rgb)]
        if variant != 3:
            parts += [_box(0, sy * (hy - arm), seat + 0.1, hx, arm, 0.1, _shade(rgb, 0.85)) for sy in (-1, 1)]
        else:  # chaise: one long side
            parts.append(_box(hx + 0.35, hy - 0.35, seat / 2, 0.35, 0.35, seat / 2, rgb))
    elif category == "bed":
        hx, hy, h = u(0.95, 1.05), (u(0.7, 0.9) if variant != 3 else u(0.45, 0.5)), u(0.45, 0.6)
        sheet = (0.92, 0.92, 0.95) if variant in (0, 1) else (0.85, 0.9, 0.82)
        parts = [
            _box(0, 0, h / 2 - 0.1, hx, hy, h / 2 - 0.1, rgb),
            _box(0, 0, h - 0.1, hx - 0.02, hy - 0.02, 0.1, sheet),
            _box(-hx + 0.03, 0, (h + 0.5) / 2, 0.03, hy, (h + 0.5) / 2, dark),
            _box(-hx + 0.25, 0, h + 0.05, 0.12, hy * 0.7, 0.06, (0.97, 0.97, 0.97)),
        ]
        if variant == 1:
            parts.append(_box(hx - 0.03, 0, h / 2, 0.03, hy, h / 2, dark))  # footboard
    elif category == "tv":
        sw, sh = u(0.45, 0.65), u(0.28, 0.4)
        stand_h = u(0.45, 0.6)
        screen = (0.04, 0.04, 0.05)
        if variant in (0, 2):  # media console
            parts = [
                _box(0, 0, stand_h / 2, 0.22, sw + 0.1, stand_h / 2, rgb),
                _box(-0.05, 0, stand_h + 0.06 + sh, 0.025, sw, sh, screen),
                _box(-0.05, 0, stand_h + 0.03, 0.08, 0.12, 0.03, dark),
            ]
        else:  # floor stand on a pole
            base = stand_h + 0.3
            parts = [
                _box(0, 0, 0.02, 0.25, 0.3, 0.02, rgb),
                Part("cylinder", (0, 0, base / 2), (0.03, base / 2), _rgba(dark)),
                _box(0, 0, base + sh, 0.025, sw, sh, screen),
            ]
        if variant == 3:
            parts.append(_box(0.027, 0, parts[-1].pos[2], 0.002, sw * 0.95, sh * 0.9, (0.1, 0.12, 0.2)))
    elif category == "toilet":
        r, seat = u(0.17, 0.21), u(0.38, 0.43)
        white = (0.95, 0.95, 0.95) if variant in (0, 1) else _shade(rgb, 1.1)
        parts = [
            Part("cylinder", (0.05, 0, seat / 2), (r, seat / 2), _rgba(white)),
            Part("cylinder", (0.05, 0, seat + 0.015), (r + 0.02, 0.015), _rgba(rgb)),
        ]
        if variant in (0, 2):
            parts.append(_box(-0.2, 0, seat + 0.2, 0.09, 0.2, 0.22, white))  # tank
        else:
            parts.append(_box(-0.22, 0, 0.55, 0.06, 0.22, 0.55, white))  # wall-hung cistern
    elif category == "plant":
        r, h = u(0.12, 0.22), u(0.25, 0.45)
        pot = rgb
        leaf = (0.16, 0.45, 0.14) if variant in (0, 1) else (0.35, 0.55, 0.18)
        pot_part = Part("cylinder", (0, 0, h / 2), (r, h / 2), _rgba(pot))
        if variant in (0, 2):
            parts = [pot_part, Part("ellipsoid", (0, 0, h + r * 1.4), (r * 1.5, r * 1.5, r * 1.6), _rgba(leaf))]
        else:  # tall palm-like plant
            parts = [
                pot_part,
                Part("cylinder", (0, 0, h + 0.3), (0.02, 0.3), _rgba((0.35, 0.25, 0.12))),
                Part("ellipsoid", (0, 0, h + 0.75), (r * 1.6, r * 1.6, 0.25), _rgba(leaf)),
            ]
        round_fp = max(r, 1.5 * r if variant in (0, 2) else 1.6 * r)
    elif category == "cabinet":
        hx, hy = u(0.2, 0.3), u(0.4, 0.8)
        h = u(0.8, 1.0) if variant in (0, 2) else u(1.6, 2.0)
        parts = [_box(0, 0, h / 2, hx, hy, h / 2, rgb)]
        n_doors = 2 if variant in (0, 1) else 3
        for i in range(n_doors):
            y = -hy + (2 * i + 1) * hy / n_doors
            parts.append(_box(hx + 0.012, y + hy / n_doors * 0.6, h * 0.55, 0.012, 0.01, 0.08, dark))
        if variant == 3:
            parts.append(_box(0, 0, h + 0.015, hx + 0.02, hy + 0.02, 0.015, dark))
    else:  # door objects are built by the layout, which knows the gap they fill
        raise ConfigError("door objects are created by aqf.sim.layout.make_door, not build_object")
    if round_fp is not None:
        shapes = [Shape("circle", (0.0, 0.0), radius=float(round_fp))]
        size = (2 * round_fp, 2 * round_fp)
    else:
        shapes, size = _bbox_footprint(parts)
    height = max(p.pos[2] + (p.size[2] if p.kind in ("box", "ellipsoid") else p.size[1]) for p in parts)
    return parts, shapes, (size[0], size[1], float(height))
