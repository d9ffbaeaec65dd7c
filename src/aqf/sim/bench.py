"""``aqf sim bench``: measured simulator speeds (single process). Targets on the 2-core CPU machine:
render_fps_224 >= 300, render_fps_128 >= 400, scene_build_ms < 50, plan_ms < 50."""

from __future__ import annotations

import copy
import os
import platform
import statistics
import time

import numpy as np

from aqf.errors import UnreachableGoalError
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.domains import layout_seed
from aqf.sim.layout import generate_apartment
from aqf.sim.world import World

TARGETS = {
    "render_fps_224": (">=", 300.0),
    "render_fps_128": (">=", 400.0),
    "scene_build_ms": ("<", 50.0),
    "plan_ms": ("<", 50.0),
}


def _poses(world: World, n: int, rng) -> np.ndarray:
    free = np.nonzero(world.grid.free_metric)[0]
    pick = world.grid.centers[free[rng.integers(len(free), size=n)]]
    return np.concatenate([pick, rng.uniform(-np.pi, np.pi, (n, 1))], axis=1)


def _render_fps(scene, cfg: SimConfig, size: int, poses: np.ndarray) -> float:
    from aqf.sim.render import SceneRenderer

    cam = copy.deepcopy(cfg.camera)
    cam.width = cam.height = size
    with SceneRenderer(scene, cam, cfg.render) as r:
        for p in poses[:10]:
            r.render_clean(*p)  # warm-up
        t = time.perf_counter()
        for p in poses:
            r.render_clean(*p)
        return len(poses) / (time.perf_counter() - t)


def run_bench(cfg: SimConfig, frames: int = 300, scenes: int = 10, seed: int = 0, progress=None) -> dict:
    from aqf.sim.gl import import_mujoco

    mujoco = import_mujoco()
    from aqf.sim.mjcf import scene_to_mjcf

    rng = np.random.default_rng(seed)
    out: dict = {}
    gen_ms, compile_ms, built = [], [], []
    for k in range(scenes):
        t = time.perf_counter()
        sc = generate_apartment(
            layout_seed("train", 50_000 + k), "train", cfg.scene, cfg.robot.radius, cfg.planner.clearance
        )
        t1 = time.perf_counter()
        mujoco.MjModel.from_xml_string(scene_to_mjcf(sc, cfg.camera))
        t2 = time.perf_counter()
        built.append(sc)
        gen_ms.append(1e3 * (t1 - t))
        compile_ms.append(1e3 * (t2 - t1))
        if progress:
            progress("scene build", k + 1, scenes)
    out["scene_generate_ms"] = statistics.median(gen_ms)
    out["mjcf_compile_ms"] = statistics.median(compile_ms)
    out["scene_build_ms"] = statistics.median([a + b for a, b in zip(gen_ms, compile_ms)])
    scene = built[0]
    world = World(scene, cfg)
    poses = _poses(world, frames, rng)
    out["render_fps_224"] = _render_fps(scene, cfg, 224, poses)
    if progress:
        progress("render", 1, 2)
    out["render_fps_128"] = _render_fps(scene, cfg, 128, poses)
    if progress:
        progress("render", 2, 2)
    # collisions: exact swept-disc checks of random 0.5 m motions
    n = 2000
    p0 = _poses(world, n, rng)[:, :2]
    ang = rng.uniform(-np.pi, np.pi, n)
    p1 = p0 + 0.5 * np.stack([np.cos(ang), np.sin(ang)], 1)
    fp = world.footprints
    t = time.perf_counter()
    for a, b in zip(p0[:500], p1[:500]):
        fp.sweep(a, b, cfg.robot.radius)
    out["collision_checks_per_s_single"] = 500 / (time.perf_counter() - t)
    t = time.perf_counter()
    for i in range(0, n, 250):
        fp.sweep_batch(p0[i : i + 250], p1[i : i + 250], cfg.robot.radius)
    out["collision_checks_per_s"] = n / (time.perf_counter() - t)
    # planning: fresh goal sets per query (grid built once per scene, as in episode generation)
    plan_ms = []
    for w in [world] + [World(sc, cfg) for sc in built[1:5]]:
        w.grid.graph(True)
        for _ in range(4):
            cats = w.scene.categories()
            cat = cats[int(rng.integers(len(cats)))]
            goals = w.goals(cat)
            if len(goals.cells) == 0:
                continue
            start = _poses(w, 1, rng)[0, :2]
            if not w.grid.is_free(start, plan=True):
                continue
            t = time.perf_counter()
            try:
                w.grid.plan(start, goals.cells)
            except UnreachableGoalError:
                continue
            plan_ms.append(1e3 * (time.perf_counter() - t))
    out["plan_ms"] = statistics.median(plan_ms) if plan_ms else float("nan")
    out["shapes_in_scene"] = int(fp.n_shapes)
    out["grid_cells"] = int(world.grid.nx * world.grid.ny)
    out["machine"] = {
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
    }
    out["mujoco_gl"] = os.environ.get("MUJOCO_GL", "")
    out["targets_met"] = {k: (out[k] >= v if op == ">=" else out[k] < v) for k, (op, v) in TARGETS.items()}
    return out
