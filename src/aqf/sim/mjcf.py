"""SceneSpec -> MuJoCo MJCF. The robot's camera rides on a mocap body named ``agent``.

Every scene object's geoms are named ``o{index}_{k}`` and walls ``wall_{k}``, so a segmentation
render maps pixels back to objects. Geoms have collisions disabled in MuJoCo (contype 0): contact
is resolved exactly in :mod:`aqf.sim.geometry`, and MuJoCo only renders.
"""

from __future__ import annotations

import numpy as np

from aqf.sim.configuration_sim import CameraConfig
from aqf.sim.domains import TextureSpec
from aqf.sim.scene import SceneSpec


def _f(v) -> str:
    return " ".join(f"{float(x):.4f}" for x in np.atleast_1d(v))


def _texture(name: str, tex: TextureSpec) -> str:
    mark = f' mark="{tex.mark}" markrgb="{_f(tex.markrgb)}"' if tex.mark != "none" else ""
    rnd = f' random="{tex.random}"' if tex.mark == "random" else ""
    return (
        f'<texture name="{name}" type="2d" builtin="{tex.builtin}" rgb1="{_f(tex.rgb1)}" '
        f'rgb2="{_f(tex.rgb2)}" width="64" height="64"{mark}{rnd}/>'
    )


def vertical_fov(cam: CameraConfig, hfov_deg: float) -> float:
    """MuJoCo takes the vertical field of view; ours is horizontal."""
    return float(np.rad2deg(2 * np.arctan(np.tan(np.deg2rad(hfov_deg) / 2) * cam.height / cam.width)))


def wall_panels(scene: SceneSpec, room_index: int, depth: float = 0.004) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre, half extents) of thin visual-only boxes covering the inner faces of a room's walls
    (the walls already have the doorway gaps, so the panels do too)."""
    room = scene.rooms[room_index]
    lo, hi = np.asarray(room.lo), np.asarray(room.hi)
    out = []
    for w in scene.walls:
        if abs(np.sin(w.yaw)) > 1e-3:
            continue
        c, h = np.asarray(w.center, dtype=np.float64), np.asarray(w.half, dtype=np.float64)
        along = 0 if h[0] >= h[1] else 1  # the axis the wall runs along
        across = 1 - along
        a0, a1 = max(c[along] - h[along], lo[along]), min(c[along] + h[along], hi[along])
        if a1 - a0 < 0.05:
            continue
        for bound, inward in ((lo[across], 1.0), (hi[across], -1.0)):
            if abs(c[across] - bound) <= h[across] + 0.02:
                centre = np.zeros(2)
                centre[along] = (a0 + a1) / 2
                centre[across] = c[across] + inward * (h[across] + depth / 2 + 0.001)
                half = np.zeros(2)
                half[along], half[across] = (a1 - a0) / 2, depth / 2
                out.append((centre, half))
    return out


def scene_to_mjcf(scene: SceneSpec, cam: CameraConfig, shadows: bool = False) -> str:
    v = scene.visual
    hfov = cam.hfov_deg + v.hfov_offset_deg
    cam_h = cam.height_m + v.camera_height_offset
    pitch = np.deg2rad(cam.pitch_deg)
    up = (-np.sin(pitch), 0.0, np.cos(pitch))  # camera looks along body +x, tilted by pitch
    assets = [
        _texture("wall_tex", v.wall_texture),
        f'<material name="wall" texture="wall_tex" texuniform="true" texrepeat="{v.wall_texture.repeat} '
        f'{v.wall_texture.repeat}"/>',
        '<material name="ceiling" rgba="0.93 0.93 0.92 1"/>',
    ]
    body = []
    styles = {st.room: st for st in v.room_styles}
    floors = [styles[i].floor_texture if i in styles else tex for i, tex in enumerate(v.floor_textures)]
    for i, (room, tex) in enumerate(zip(scene.rooms, floors)):
        assets.append(_texture(f"floor_tex{i}", tex))
        assets.append(
            f'<material name="floor{i}" texture="floor_tex{i}" texuniform="true" '
            f'texrepeat="{tex.repeat} {tex.repeat}"/>'
        )
        c = (np.asarray(room.lo) + np.asarray(room.hi)) / 2
        h = (np.asarray(room.hi) - np.asarray(room.lo)) / 2
        body.append(
            f'<geom name="floor_{i}" type="box" pos="{_f([c[0], c[1], -0.01])}" '
            f'size="{_f([h[0] + 0.06, h[1] + 0.06, 0.01])}" material="floor{i}"/>'
        )
    lo, hi = np.asarray(scene.lo), np.asarray(scene.hi)
    c, h = (lo + hi) / 2, (hi - lo) / 2 + 0.5
    body.append(
        f'<geom name="ceiling" type="box" pos="{_f([c[0], c[1], scene.wall_height + 0.02])}" '
        f'size="{_f([h[0], h[1], 0.02])}" material="ceiling"/>'
    )
    body.append(
        f'<geom name="ground" type="box" pos="{_f([c[0], c[1], -0.04])}" size="{_f([h[0], h[1], 0.02])}" '
        f'rgba="0.3 0.3 0.3 1"/>'
    )
    for k, w in enumerate(scene.walls):
        body.append(
            f'<geom name="wall_{k}" type="box" pos="{_f([w.center[0], w.center[1], scene.wall_height / 2])}" '
            f'size="{_f([w.half[0], w.half[1], scene.wall_height / 2])}" euler="0 0 {w.yaw:.5f}" '
            f'material="wall"/>'
        )
    lights = []
    for st in styles.values():
        assets.append(_texture(f"room_wall_tex{st.room}", st.wall_texture))
        assets.append(
            f'<material name="room_wall{st.room}" texture="room_wall_tex{st.room}" texuniform="true" '
            f'texrepeat="{st.wall_texture.repeat} {st.wall_texture.repeat}"/>'
        )
        for k, (pc, ph) in enumerate(wall_panels(scene, st.room)):
            body.append(
                f'<geom name="panel_{st.room}_{k}" type="box" pos="{_f([pc[0], pc[1], scene.wall_height / 2])}" '
                f'size="{_f([ph[0], ph[1], scene.wall_height / 2])}" material="room_wall{st.room}"/>'
            )
        rc = scene.rooms[st.room].center
        lights.append(
            f'<light name="room_light{st.room}" directional="false" '
            f'pos="{_f([rc[0], rc[1], scene.wall_height - 0.1])}" '
            f'dir="0 0 -1" cutoff="80" exponent="1" attenuation="1 0 0.08" diffuse="{_f(st.light_rgb)}" '
            f'specular="0 0 0" castshadow="false"/>'
        )
    for o in scene.objects:
        parts = []
        for k, p in enumerate(o.parts):
            look = f'material="{p.material}"' if p.material else f'rgba="{_f(p.rgba)}"'
            size = p.size if p.kind != "cylinder" else p.size[:2]
            parts.append(
                f'<geom name="o{o.index}_{k}" type="{p.kind}" pos="{_f(p.pos)}" size="{_f(size)}" '
                f'euler="0 0 {p.yaw:.5f}" {look}/>'
            )
        body.append(
            f'<body name="obj{o.index}" pos="{_f([o.center[0], o.center[1], 0.0])}" '
            f'euler="0 0 {o.yaw:.5f}">' + "".join(parts) + "</body>"
        )
    fovy = vertical_fov(cam, hfov)
    body.append(
        '<body name="agent" mocap="true" pos="0 0 0">'
        f'<camera name="rgb" pos="0 0 {cam_h:.4f}" fovy="{fovy:.4f}" '
        f'xyaxes="0 -1 0 {_f(up)}"/></body>'
    )
    span = float(np.linalg.norm(hi - lo))
    light_pos = [c[0], c[1], scene.wall_height - 0.05]
    shadow = "true" if shadows else "false"
    return f"""<mujoco model="{scene.name}">
  <compiler angle="radian"/>
  <option timestep="0.05" gravity="0 0 0"/>
  <visual>
    <global offwidth="{max(cam.width, 640)}" offheight="{max(cam.height, 480)}"/>
    <quality shadowsize="{2048 if shadows else 0}" offsamples="0" numslices="16" numstacks="8"/>
    <headlight ambient="{v.ambient:.3f} {v.ambient:.3f} {v.ambient:.3f}" diffuse="0.15 0.15 0.15" specular="0 0 0"/>
    <map znear="0.02" zfar="{max(30.0, span * 1.5):.1f}"/>
  </visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>{"".join(assets)}</asset>
  <worldbody>
    <light name="sun" directional="true" pos="{_f(light_pos)}" dir="{_f(v.light_dir)}" diffuse="{_f(v.light_rgb)}"
           specular="0.05 0.05 0.05" castshadow="{shadow}"/>
    {"".join(lights)}
    {"".join(body)}
  </worldbody>
</mujoco>"""
