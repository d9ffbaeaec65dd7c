"""Top-down map of a scene (PIL): rooms, walls, objects by category, doors, goal view points,
probe regions, a path and the robot. Returns an RGB uint8 array."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from aqf.sim.scene import SceneSpec

CATEGORY_COLORS = {
    "chair": (230, 126, 34),
    "table": (142, 68, 173),
    "fridge": (41, 128, 185),
    "sofa": (192, 57, 43),
    "bed": (22, 160, 133),
    "tv": (44, 62, 80),
    "toilet": (127, 140, 141),
    "plant": (39, 174, 96),
    "cabinet": (160, 110, 60),
    "door": (120, 80, 40),
}
ROOM_COLORS = {
    "living": (245, 240, 225),
    "kitchen": (235, 245, 235),
    "bedroom": (235, 238, 250),
    "bathroom": (235, 250, 250),
    "study": (250, 240, 240),
    "corridor": (238, 238, 238),
    "hall": (238, 238, 238),
}


class MapCanvas:
    """World -> pixel transform plus drawing helpers. ``scale``: pixels per metre."""

    def __init__(self, scene: SceneSpec, scale: float = 40.0, margin: float = 0.4) -> None:
        self.scene = scene
        self.scale = scale
        self.lo = np.asarray(scene.lo) - margin
        self.hi = np.asarray(scene.hi) + margin
        size = ((self.hi - self.lo) * scale).astype(int) + 1
        self.image = Image.new("RGB", (int(size[0]), int(size[1])), (200, 200, 200))
        self.draw = ImageDraw.Draw(self.image, "RGBA")

    def px(self, xy) -> tuple[float, float]:
        x, y = float(xy[0]), float(xy[1])
        return ((x - self.lo[0]) * self.scale, (self.hi[1] - y) * self.scale)

    def polygon(self, pts, fill=None, outline=None, width=1) -> None:
        self.draw.polygon([self.px(p) for p in pts], fill=fill, outline=outline, width=width)

    def box(self, center, half, yaw, fill, outline=None) -> None:
        c, s = np.cos(yaw), np.sin(yaw)
        corners = [(-half[0], -half[1]), (half[0], -half[1]), (half[0], half[1]), (-half[0], half[1])]
        self.polygon([(center[0] + c * x - s * y, center[1] + s * x + c * y) for x, y in corners], fill, outline)

    def circle(self, center, r, fill, outline=None) -> None:
        x, y = self.px(center)
        rr = r * self.scale
        self.draw.ellipse([x - rr, y - rr, x + rr, y + rr], fill=fill, outline=outline)

    def line(self, pts, fill, width=2) -> None:
        if len(pts) >= 2:
            self.draw.line([self.px(p) for p in pts], fill=fill, width=width)

    def robot(self, x, y, yaw, radius, color=(220, 30, 30)) -> None:
        self.circle((x, y), radius, fill=color + (200,), outline=(0, 0, 0))
        self.line([(x, y), (x + 1.8 * radius * np.cos(yaw), y + 1.8 * radius * np.sin(yaw))], (0, 0, 0), 2)

    def array(self) -> np.ndarray:
        return np.asarray(self.image)


def draw_scene(
    scene: SceneSpec,
    scale: float = 40.0,
    view_points: dict | None = None,
    path: np.ndarray | None = None,
    trail: np.ndarray | None = None,
    robot: tuple | None = None,
    robot_radius: float = 0.18,
    labels: bool = True,
) -> MapCanvas:
    cv = MapCanvas(scene, scale)
    for room in scene.rooms:
        cv.polygon(
            [room.lo, (room.hi[0], room.lo[1]), room.hi, (room.lo[0], room.hi[1])],
            fill=ROOM_COLORS.get(room.kind, (240, 240, 240)),
        )
    for name, poly in scene.regions.items():
        cv.polygon(poly, fill=(52, 152, 219, 50), outline=(52, 152, 219, 255))
    for poly in scene.forbidden:
        cv.polygon(poly, fill=(231, 76, 60, 28))
    if view_points:
        for pts in view_points.values():
            for p in pts:
                cv.circle(p, 0.03, fill=(46, 204, 113, 160))
    for w in scene.walls:
        cv.box(w.center, w.half, w.yaw, fill=(40, 40, 40))
    for o in scene.objects:
        col = CATEGORY_COLORS.get(o.category, (100, 100, 100))
        for sh in o.world_shapes():
            if sh.kind == "box":
                cv.box(sh.center, sh.half, sh.yaw, fill=col + (230,), outline=(0, 0, 0))
            else:
                cv.circle(sh.center, sh.radius, fill=col + (230,), outline=(0, 0, 0))
        if labels and o.category != "door":
            x, y = cv.px(o.center)
            cv.draw.text((x - 8, y - 5), o.category[:3], fill=(255, 255, 255))
    if path is not None:
        cv.line(path, (52, 73, 94), 2)
    if trail is not None:
        cv.line(trail[:, :2], (231, 76, 60), 2)
    if robot is not None:
        cv.robot(robot[0], robot[1], robot[2], robot_radius)
    return cv
