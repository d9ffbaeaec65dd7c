"""Offscreen first-person rendering (RGB and object segmentation) of a scene with MuJoCo.

Sensor effects of the scene's visual domain (Gaussian noise, box blur) are applied to RGB frames
with a seeded generator, so the same scene, poses and seed give identical pixels.
"""

from __future__ import annotations

import numpy as np

from aqf.sim.configuration_sim import CameraConfig, RenderConfig
from aqf.sim.gl import import_mujoco, render_error, require_gl
from aqf.sim.mjcf import scene_to_mjcf
from aqf.sim.offscreen import ModelRenderer
from aqf.sim.scene import SceneSpec

BACKGROUND = -1  # segmentation label of walls, floor, ceiling


class SceneRenderer:
    """Renders a scene from robot poses.

    Args:
        scene: the scene to draw.
        camera: camera intrinsics and mounting.
        render: backend and shadow options.
        seed: seed of the sensor-noise generator.
    """

    def __init__(
        self, scene: SceneSpec, camera: CameraConfig, render: RenderConfig | None = None, seed: int = 0
    ) -> None:
        render = render or RenderConfig()
        require_gl()
        mujoco = import_mujoco()
        self._mj = mujoco
        self.scene = scene
        self.camera = camera
        self.model = mujoco.MjModel.from_xml_string(scene_to_mjcf(scene, camera, render.shadows))
        self.data = mujoco.MjData(self.model)
        try:
            # one MjrContext on this thread's shared GL context draws RGB and segmentation at
            # every size (aqf.sim.offscreen: a fresh GL context per renderer cost ~0.12 s each)
            self._renderer = ModelRenderer(mujoco, self.model)
        except Exception as exc:  # GL start failures surface as assorted exception types
            raise render_error(exc) from None
        self._cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "rgb")
        self._rng = np.random.default_rng([int(seed), int(scene.seed), 31337])
        # geom id -> scene object index (BACKGROUND for walls / floor / ceiling)
        lut = np.full(self.model.ngeom + 1, BACKGROUND, dtype=np.int32)
        for g in range(self.model.ngeom):
            name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if name.startswith("o") and "_" in name:
                lut[g] = int(name[1:].split("_", 1)[0])
        self._geom_to_object = lut

    def _set_pose(self, x: float, y: float, yaw: float) -> None:
        self.data.mocap_pos[0] = (x, y, 0.0)
        self.data.mocap_quat[0] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_camlight(self.model, self.data)

    def render_clean(self, x: float, y: float, yaw: float) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 without sensor effects."""
        self._set_pose(x, y, yaw)
        return self._renderer.render(self.data, self._cam, self.camera.height, self.camera.width)

    def rgb(self, x: float, y: float, yaw: float, rng: np.random.Generator | None = None) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 with the domain's sensor noise and blur.

        Noise is drawn from ``rng`` when given (so a frame's pixels depend only on that generator),
        else from the renderer's own generator, in call order."""
        img = self.render_clean(x, y, yaw)
        v = self.scene.visual
        if v.blur_kernel <= 1 and v.noise_std <= 0:
            return img
        out = img.astype(np.float32)
        if v.blur_kernel > 1:
            out = _box_blur(out, v.blur_kernel)
        if v.noise_std > 0:
            out += (rng or self._rng).normal(0.0, v.noise_std, size=out.shape).astype(np.float32)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)

    def segmentation(self, x: float, y: float, yaw: float, downscale: int = 1) -> np.ndarray:
        """(H, W) int32 scene-object index per pixel, BACKGROUND (-1) for walls, floor and ceiling.

        ``downscale`` > 1 renders at (H // downscale, W // downscale), which is faster when only
        which objects are visible matters."""
        self._set_pose(x, y, yaw)
        ds = max(1, int(downscale))
        h, w = max(1, self.camera.height // ds), max(1, self.camera.width // ds)
        seg = self._renderer.render(self.data, self._cam, h, w, segmentation=True)
        geom = seg[..., 0]
        obj_type = seg[..., 1]
        geom = np.where(obj_type == int(self._mj.mjtObj.mjOBJ_GEOM), geom, -1)
        return self._geom_to_object[np.clip(geom, -1, None)]

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> "SceneRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _box_blur(img: np.ndarray, k: int) -> np.ndarray:
    """Separable box blur with edge padding; img (H, W, C) float32."""
    pad = k // 2
    p = np.pad(img, ((pad, pad), (0, 0), (0, 0)), mode="edge")
    c = np.cumsum(p, axis=0, dtype=np.float32)
    c = np.concatenate([np.zeros_like(c[:1]), c], axis=0)
    out = (c[k:] - c[:-k]) / k
    p = np.pad(out, ((0, 0), (pad, pad), (0, 0)), mode="edge")
    c = np.cumsum(p, axis=1, dtype=np.float32)
    c = np.concatenate([np.zeros_like(c[:, :1]), c], axis=1)
    return (c[:, k:] - c[:, :-k]) / k
