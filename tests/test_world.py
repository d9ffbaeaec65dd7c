import hashlib

import numpy as np
import pytest

from aqf.errors import AQFError, ConfigError
from aqf.sim.configuration_sim import SceneConfig
from aqf.sim.domains import DOMAINS, check_layout_seed, layout_seed
from aqf.sim.layout import generate_apartment
from aqf.sim.objects import CATEGORIES, build_object
from aqf.sim.robot import Pose, Robot, TrajectoryController
from aqf.sim.world import World


def test_scene_is_pure_function_of_seed():
    a = generate_apartment(layout_seed("train", 3), "train", SceneConfig())
    b = generate_apartment(layout_seed("train", 3), "train", SceneConfig())
    c = generate_apartment(layout_seed("train", 4), "train", SceneConfig())
    assert a.geom_signature() == b.geom_signature()
    assert a.visual == b.visual
    assert a.geom_signature() != c.geom_signature()


def test_apartments_have_rooms_doors_and_all_categories():
    seen = set()
    for i in range(12):
        sc = generate_apartment(layout_seed("train", i), "train", SceneConfig())
        assert len(sc.rooms) >= 3 and len(sc.doors) >= len(sc.rooms) - 1
        seen |= set(sc.categories())
        kinds = {r.kind for r in sc.rooms}
        assert {"kitchen", "living", "bedroom"} <= kinds
    assert seen == set(CATEGORIES)


def test_domains_are_disjoint():
    tr, sh = DOMAINS["train"], DOMAINS["shifted"]
    assert not {t.key() for t in tr.floor_textures + tr.wall_textures} & {
        t.key() for t in sh.floor_textures + sh.wall_textures
    }
    assert not {t.name for t in tr.floor_textures + tr.wall_textures} & {
        t.name for t in sh.floor_textures + sh.wall_textures
    }
    assert not {n for n, _ in tr.palette} & {n for n, _ in sh.palette}
    assert not {c for _, c in tr.palette} & {c for _, c in sh.palette}
    assert not set(tr.object_variants) & set(sh.object_variants)
    train_seeds = {layout_seed("train", i) for i in range(5000)}
    shifted_seeds = {layout_seed("shifted", i) for i in range(5000)}
    assert not train_seeds & shifted_seeds
    with pytest.raises(ConfigError, match="other domain"):
        check_layout_seed("train", layout_seed("shifted", 0))
    sc = generate_apartment(layout_seed("shifted", 2), "shifted", SceneConfig())
    assert all(o.variant in sh.object_variants for o in sc.objects)
    assert all(t in sh.floor_textures for t in sc.visual.floor_textures)


def test_unknown_category_rejected():
    with pytest.raises(ConfigError, match="unknown object category 'sofaa'"):
        build_object("sofaa", 0, (1, 1, 1), np.random.default_rng(0))


@pytest.fixture(scope="module")
def world(sim_cfg):
    return World(generate_apartment(layout_seed("train", 0), "train", sim_cfg.scene), sim_cfg)


def _clear_ray(world, rng):
    """A free start and heading whose ray meets a wall (owner -1) at 1.5-6 m."""
    fp = world.footprints
    free = np.nonzero(world.grid.free_plan)[0]
    for _ in range(500):
        p = world.grid.centers[free[rng.integers(len(free))]]
        yaw = rng.uniform(-np.pi, np.pi)
        end = p + 20 * np.array([np.cos(yaw), np.sin(yaw)])
        t, owner = fp.sweep(p, end, world.cfg.robot.radius)
        if owner == -1 and 1.5 < 20 * t < 6:
            return p, yaw, 20 * t
    raise AssertionError("no ray found")


def test_driving_into_a_wall_collides_and_stops_at_contact(world):
    rng = np.random.default_rng(1)
    p, yaw, dist = _clear_ray(world, rng)
    robot = world.make_robot(Pose(p[0], p[1], yaw))
    hits = [robot.step(world.cfg.robot.max_speed, 0.0) for _ in range(int(2 * dist / (0.5 * 0.05)) + 10)]
    assert any(hits) and robot.collisions >= 1
    travelled = np.linalg.norm(robot.pose.xy - p)
    assert travelled == pytest.approx(dist, abs=3e-3)
    # stopped at the wall: never penetrates
    assert world.footprints.distance(robot.pose.xy[None])[0] >= world.cfg.robot.radius - 1e-9


def test_fast_motion_cannot_tunnel(world, sim_cfg):
    from aqf.sim.configuration_sim import RobotConfig

    p, yaw, dist = _clear_ray(world, np.random.default_rng(2))
    fast = Robot(world.footprints, RobotConfig(radius=sim_cfg.robot.radius, max_speed=3.0), Pose(p[0], p[1], yaw))
    assert fast.step(3.0, 0.0, dt=10.0) is True  # one 30 m step towards a wall 1.5-6 m away
    assert fast.collisions == 1
    assert np.linalg.norm(fast.pose.xy - p) == pytest.approx(dist, abs=3e-3)
    assert world.footprints.distance(fast.pose.xy[None])[0] >= sim_cfg.robot.radius - 1e-9
    slow = world.make_robot(Pose(p[0], p[1], yaw))
    assert slow.step(1000.0, 0.0, dt=0.05) is False  # speed is clipped to max_speed
    assert np.linalg.norm(slow.pose.xy - p) == pytest.approx(sim_cfg.robot.max_speed * 0.05)


def test_controller_tracks_local_trajectory_and_respects_limits(world, sim_cfg):
    ctrl = TrajectoryController(sim_cfg.controller, sim_cfg.robot)
    fp = type(world.footprints)()  # empty world
    robot = Robot(fp, sim_cfg.robot, Pose(0.0, 0.0, 0.0))
    k = np.arange(1, 9)
    traj = np.stack([0.2 * k, np.zeros(8), np.ones(8), np.zeros(8)], 1)  # 0.4 m/s straight
    res = ctrl.execute(robot, traj)
    assert not res.collided and res.steps_executed == 8
    assert robot.pose.x == pytest.approx(1.6, abs=0.05) and abs(robot.pose.y) < 1e-6
    steps = np.diff(res.poses, axis=0)
    assert (np.linalg.norm(steps[:, :2], axis=1) <= sim_cfg.robot.max_speed * sim_cfg.robot.sim_dt + 1e-9).all()
    robot2 = Robot(fp, sim_cfg.robot, Pose(0.0, 0.0, 0.0))
    turn = np.array([[0.0, 0.0, np.cos(a), np.sin(a)] for a in np.linspace(np.pi / 8, np.pi, 8)])
    res2 = ctrl.execute(robot2, turn)
    dyaw = np.abs(np.diff(np.unwrap(res2.poses[:, 2])))
    assert dyaw.max() <= np.deg2rad(sim_cfg.robot.max_turn_rate_deg) * sim_cfg.robot.sim_dt + 1e-9
    assert abs(abs(robot2.pose.yaw) - np.pi) < 0.05
    with pytest.raises(AQFError, match=r"shape \(K, 4\)"):
        ctrl.execute(robot2, np.zeros((8, 3)))
    with pytest.raises(AQFError, match="NaN"):
        ctrl.execute(robot2, np.full((8, 4), np.nan))


def test_start_inside_obstacle_rejected(world):
    wall = world.scene.walls[0]
    with pytest.raises(AQFError, match="overlaps an obstacle"):
        world.make_robot(Pose(wall.center[0], wall.center[1], 0.0))


def test_same_seed_identical_pixels(sim_cfg):
    from aqf.sim.render import SceneRenderer

    hashes = []
    for _ in range(2):
        for domain in ("train", "shifted"):
            sc = generate_apartment(layout_seed(domain, 5), domain, sim_cfg.scene)
            c = sc.rooms[0].center
            with SceneRenderer(sc, sim_cfg.camera, seed=3) as r:
                img = np.concatenate([r.rgb(c[0], c[1], a) for a in (0.0, 1.5, 3.0)])
                assert img.shape == (3 * sim_cfg.camera.height, sim_cfg.camera.width, 3) and img.std() > 5
                hashes.append(hashlib.sha256(img.tobytes()).hexdigest())
    assert hashes[0] == hashes[2] and hashes[1] == hashes[3] and hashes[0] != hashes[1]


def test_segmentation_finds_objects_in_view(sim_cfg):
    from aqf.sim.render import SceneRenderer

    sc = generate_apartment(layout_seed("train", 0), "train", sim_cfg.scene)
    w = World(sc, sim_cfg)
    obj = next(o for o in sc.objects if o.category == "fridge")
    vp = w.goals("fridge").view_points[obj.index]
    far = vp[np.argmax(np.linalg.norm(vp - np.asarray(obj.center), axis=1))]
    d = np.asarray(obj.center) - far
    with SceneRenderer(sc, sim_cfg.camera) as r:
        seg = r.segmentation(far[0], far[1], float(np.arctan2(d[1], d[0])))
    assert (seg == obj.index).sum() > 100
    assert set(np.unique(seg)) <= set(range(-1, len(sc.objects)))


def test_missing_gl_library_is_a_clear_error(monkeypatch):
    from aqf.sim import gl

    monkeypatch.setitem(gl._state, "backend", None)
    monkeypatch.setitem(gl._state, "error", "egl: cannot open libEGL.so.1; osmesa: libOSMesa.so missing")
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(gl, "configure_gl", lambda preferred="auto": None)
    with pytest.raises(gl.GLUnavailableError, match="libegl1.*libosmesa6"):
        gl.require_gl()


def test_fast_robot_stepping_agrees_with_exact_sweeps(sim_cfg):
    """The robot's free-ball shortcut and cached nearby shapes give the same motion as sweeping every
    step against the whole scene, including motions that end in contact."""
    from aqf.sim.layout import generate_apartment
    from aqf.sim.robot import Pose, Robot
    from aqf.sim.world import World

    scene = generate_apartment(2, "train", sim_cfg.scene, sim_cfg.robot.radius, sim_cfg.planner.clearance)
    world = World(scene, sim_cfg)
    rng = np.random.default_rng(0)
    free = np.nonzero(world.grid.free_metric)[0]
    total_hits = 0
    for trial in range(12):
        start = world.grid.centers[free[rng.integers(len(free))]]
        fast = Robot(world.footprints, sim_cfg.robot, Pose(start[0], start[1], rng.uniform(-np.pi, np.pi)))
        ref = Pose(fast.pose.x, fast.pose.y, fast.pose.yaw)
        hits_ref = 0
        for _ in range(200):
            v, w = rng.uniform(0.2, 0.5), rng.uniform(-1.0, 1.0)
            fast.step(v, w)
            # reference: the same unicycle step swept against every shape of the scene
            dt = sim_cfg.robot.sim_dt
            yaw_mid = ref.yaw + 0.5 * w * dt
            p0 = np.array([ref.x, ref.y])
            disp = v * dt * np.array([np.cos(yaw_mid), np.sin(yaw_mid)])
            t, _ = world.footprints.sweep(p0, p0 + disp, sim_cfg.robot.radius)
            if t < 1.0:
                hits_ref += 1
                t = max(0.0, t - 2e-3 / np.linalg.norm(disp))
            p1 = p0 + t * disp
            ref = Pose(
                float(p1[0]), float(p1[1]), float(np.arctan2(np.sin(ref.yaw + w * dt), np.cos(ref.yaw + w * dt)))
            )
            assert abs(fast.pose.x - ref.x) < 1e-9 and abs(fast.pose.y - ref.y) < 1e-9, trial
        assert fast.collisions == hits_ref
        total_hits += hits_ref
    assert total_hits > 0  # contacts were part of what was compared


def test_the_randomized_domain_is_broad_and_shares_no_look_with_the_shifted_one():
    from aqf.data.grammar import COLORS
    from aqf.sim.domains import _randomized_domain

    rz, tr, sh = DOMAINS["randomized"], DOMAINS["train"], DOMAINS["shifted"]
    assert rz == _randomized_domain()  # drawn from a fixed seed: the same on every import
    looks = {t.key() for t in rz.floor_textures + rz.wall_textures}
    assert len(looks) == 64 and len(rz.palette) == 48
    for other in (tr, sh):
        assert not looks & {t.key() for t in other.floor_textures + other.wall_textures}
        assert not {c for _, c in rz.palette} & {c for _, c in other.palette}
    # the training domain's object instances and layouts, so only the look is new
    assert rz.object_variants == tr.object_variants and not set(rz.object_variants) & set(sh.object_variants)
    assert layout_seed("randomized", 7) == layout_seed("train", 7)
    # its colours are named with words the grammar already has (the vocabulary does not change)
    assert {n for n, _ in rz.palette} <= {n for d in (tr, sh) for n, _ in d.palette} == set(COLORS)
    # its nuisance ranges span both other domains'
    for field in ("light_intensity", "ambient", "camera_height_jitter", "hfov_jitter_deg", "noise_std"):
        lo, hi = getattr(rz, field)
        assert all(lo <= getattr(d, field)[0] and getattr(d, field)[1] <= hi for d in (tr, sh)), field
