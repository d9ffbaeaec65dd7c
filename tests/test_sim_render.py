"""The shared-context offscreen renderer draws what ``mujoco.Renderer`` draws."""

import threading

import numpy as np

from aqf.sim.domains import layout_seed
from aqf.sim.gl import import_mujoco, require_gl
from aqf.sim.layout import generate_apartment
from aqf.sim.mjcf import scene_to_mjcf
from aqf.sim.offscreen import ModelRenderer, shared_gl_context
from aqf.sim.render import SceneRenderer


def _poses(scene, n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        c = np.asarray(scene.rooms[int(rng.integers(len(scene.rooms)))].center)
        yield float(c[0]), float(c[1]), float(rng.uniform(-np.pi, np.pi))


def test_model_renderer_matches_mujoco_renderer(sim_cfg):
    """RGB at the camera's size and segmentation at full and a quarter size, several scenes of
    both domains: bit-identical to one ``mujoco.Renderer`` per size (what SceneRenderer used)."""
    require_gl()
    mj = import_mujoco()
    cam = sim_cfg.camera
    compared = 0
    for domain, k in (("train", 1), ("shifted", 2), ("train", 7)):
        scene = generate_apartment(layout_seed(domain, k), domain, sim_cfg.scene)
        model = mj.MjModel.from_xml_string(scene_to_mjcf(scene, cam, False))
        data = mj.MjData(model)
        cam_id = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, "rgb")
        ours = ModelRenderer(mj, model)
        full = mj.Renderer(model, cam.height, cam.width)
        small = mj.Renderer(model, cam.height // 4, cam.width // 4)
        try:
            for x, y, yaw in _poses(scene, 3, k):
                data.mocap_pos[0] = (x, y, 0.0)
                data.mocap_quat[0] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
                mj.mj_kinematics(model, data)
                mj.mj_camlight(model, data)
                full.update_scene(data, camera=cam_id)
                ref_rgb = full.render()
                got = ours.render(data, cam_id, cam.height, cam.width)
                assert got.dtype == np.uint8 and got.shape == ref_rgb.shape and ref_rgb.std() > 5
                assert np.array_equal(got, ref_rgb)
                for r, h, w in ((full, cam.height, cam.width), (small, cam.height // 4, cam.width // 4)):
                    r.enable_segmentation_rendering()
                    r.update_scene(data, camera=cam_id)
                    ref_seg = r.render()
                    r.disable_segmentation_rendering()
                    got = ours.render(data, cam_id, h, w, segmentation=True)
                    assert got.shape == ref_seg.shape == (h, w, 2) and (ref_seg[..., 0] >= 0).any()
                    assert np.array_equal(got, ref_seg)
                compared += 1
        finally:
            ours.close()
            full.close()
            small.close()
    assert compared == 9


def test_scene_renderers_share_one_gl_context_per_thread(sim_cfg):
    """Renderers of one thread reuse its context (the segmentation of any size included); another
    thread gets its own and draws the same pixels."""
    scene = generate_apartment(layout_seed("train", 3), "train", sim_cfg.scene)
    c = scene.rooms[0].center
    with SceneRenderer(scene, sim_cfg.camera, seed=1) as a:
        ctx = shared_gl_context(import_mujoco(), 8, 8)
        img, seg = a.rgb(c[0], c[1], 0.5), a.segmentation(c[0], c[1], 0.5, downscale=4)
    with SceneRenderer(scene, sim_cfg.camera, seed=1) as b:
        assert shared_gl_context(import_mujoco(), 8, 8) is ctx
        assert np.array_equal(b.rgb(c[0], c[1], 0.5), img)
        assert np.array_equal(b.segmentation(c[0], c[1], 0.5, downscale=4), seg)
    out = {}

    def other():
        with SceneRenderer(scene, sim_cfg.camera, seed=1) as r:
            out["ctx"] = shared_gl_context(import_mujoco(), 8, 8)
            out["img"] = r.rgb(c[0], c[1], 0.5)

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert out["ctx"] is not ctx and np.array_equal(out["img"], img)


def test_renderers_open_at_once_draw_what_each_draws_alone(sim_cfg):
    """A batched closed loop keeps one renderer per environment open on the thread's one context."""
    scenes = [generate_apartment(layout_seed(d, k), d, sim_cfg.scene) for d, k in (("train", 1), ("shifted", 2))]

    def frames(r, s):
        c = s.rooms[0].center
        # the sensor noise from a generator of its own per frame (the renderer's own runs on)
        rgb = [r.rgb(c[0], c[1], a, rng=np.random.default_rng(7)) for a in (0.0, 1.0)]
        return rgb + [r.segmentation(c[0], c[1], 1.0, 4)]

    alone = []
    for s in scenes:
        with SceneRenderer(s, sim_cfg.camera, seed=1) as r:
            alone.append(frames(r, s))
    open_at_once = [SceneRenderer(s, sim_cfg.camera, seed=1) for s in scenes]
    try:
        for _ in range(2):  # interleaved
            for r, s, ref in zip(open_at_once, scenes, alone):
                assert all(np.array_equal(a, b) for a, b in zip(frames(r, s), ref))
    finally:
        for r in open_at_once:
            r.close()
