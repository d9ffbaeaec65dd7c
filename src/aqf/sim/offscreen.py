"""MuJoCo offscreen rendering on one GL context per thread.

Why not ``mujoco.Renderer``: each instance opens its own GL context, and on software GL (OSMesa,
or EGL on llvmpipe, what this project's CPU machines have) the first ``MjrContext`` made in a fresh
GL context costs ~0.12 s, against ~4 ms for every further one in the same context (measured on the
2-core CPU, 2026-12-24). A scene's RGB and segmentation renderers are two such contexts, so every
scene the data splits, the vision tower's frames, the probes and the closed loop draw paid ~0.25 s
before its first frame. :class:`ModelRenderer` renders the same pixels as ``mujoco.Renderer``
(the same calls, ``tests/test_sim_render.py`` compares them) with the model's ``MjrContext`` bound
to the calling thread's shared GL context (:func:`shared_gl_context`), and draws RGB and
segmentation at any size up to the model's offscreen buffer from that one ``MjrContext``.

A GL context is current in one thread, so the shared context is per thread, and per process: a
forked child opens its own instead of using its parent's (the project's render workers are spawned,
so this is a guard, not a path they take).
"""

from __future__ import annotations

import os
import threading

import numpy as np

_local = threading.local()
_retired: list = []  # contexts replaced in a thread, kept open (see shared_gl_context)


def shared_gl_context(mujoco, width: int, height: int):
    """This thread's GL context (made current), at least ``width`` x ``height``; opened on first
    use and kept until the process exits. ``mujoco`` is the imported module (after
    :func:`aqf.sim.gl.require_gl` chose the backend)."""
    ctx = getattr(_local, "ctx", None)
    if ctx is not None and (_local.pid != os.getpid() or _local.size[0] < width or _local.size[1] < height):
        # a forked child's inherited context is its parent's, and a smaller one may still serve
        # open renderers: neither is freed here (the renderers keep theirs)
        _retired.append(ctx)
        ctx = None
    if ctx is None:
        size = (max(width, 640), max(height, 480))
        ctx = mujoco.GLContext(*size)
        _local.ctx, _local.pid, _local.size = ctx, os.getpid(), size
    ctx.make_current()
    return ctx


class ModelRenderer:
    """Offscreen RGB and segmentation frames of one MuJoCo model from a fixed camera.

    Args:
        mujoco: the imported ``mujoco`` module.
        model: the ``MjModel``; its ``vis.global_.offwidth`` / ``offheight`` bound the frame size.
        max_geom: capacity of the abstract scene.

    ``render(data, camera, height, width, segmentation=False)`` ->
    (height, width, 3) uint8 RGB, or (height, width, 2) int32 (object id, object type) per pixel,
    (-1, -1) where no geom is drawn; both as ``mujoco.Renderer.render`` returns them.
    """

    def __init__(self, mujoco, model, max_geom: int = 10000) -> None:
        self._mj = mujoco
        self._model = model
        self._buffer = (int(model.vis.global_.offwidth), int(model.vis.global_.offheight))
        self._gl = shared_gl_context(mujoco, *self._buffer)
        self._scene = mujoco.MjvScene(model=model, maxgeom=max_geom)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR

    def render(self, data, camera: int, height: int, width: int, segmentation: bool = False) -> np.ndarray:
        mj = self._mj
        if self._context is None:
            raise RuntimeError("render called after close")
        if not (0 < width <= self._buffer[0] and 0 < height <= self._buffer[1]):
            raise ValueError(f"frame {width}x{height} outside the model's offscreen buffer {self._buffer}")
        self._camera.fixedcamid = int(camera)
        everything = mj.mjtCatBit.mjCAT_ALL.value
        mj.mjv_updateScene(self._model, data, self._option, None, self._camera, everything, self._scene)
        flags = self._scene.flags.copy()
        if segmentation:
            self._scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = True
            self._scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            self._gl.make_current()
            mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
            rect = mj.MjrRect(0, 0, int(width), int(height))
            mj.mjr_render(rect, self._scene, self._context)
            rgb = np.empty((int(height), int(width), 3), dtype=np.uint8)
            mj.mjr_readPixels(rgb, None, rect, self._context)
        finally:
            np.copyto(self._scene.flags, flags)
        rgb = np.flipud(rgb)  # GL rows start at the bottom
        if not segmentation:
            return np.ascontiguousarray(rgb)
        seg = rgb.astype(np.uint32)
        segid = seg[..., 0] + seg[..., 1] * (1 << 8) + seg[..., 2] * (1 << 16)
        # segid 0 is the background; a drawn geom's colour encodes its segid + 1
        lut = np.full((self._scene.ngeom + 1, 2), -1, dtype=np.int32)
        geoms = [g for g in self._scene.geoms[: self._scene.ngeom] if g.segid != -1]
        if geoms:
            ids = np.array([g.segid + 1 for g in geoms], np.int32)
            lut[ids, 0] = [g.objid for g in geoms]
            lut[ids, 1] = [g.objtype for g in geoms]
        return lut[segid]

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None


__all__ = ["ModelRenderer", "shared_gl_context"]
