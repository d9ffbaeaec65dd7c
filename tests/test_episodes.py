import gzip
import json

import numpy as np
import pytest

from aqf.errors import ConfigError, EpisodeFileError, UnreachableGoalError
from aqf.sim.episodes import goals_key, habitat_quat_to_yaw, load_episodes, save_episodes, yaw_to_habitat_quat
from aqf.sim.expert import run_expert
from aqf.sim.geometry import point_in_polygon
from aqf.sim.probes import PROBES, build_probe
from aqf.sim.scenarios import (
    CLOSED_LOOP_SCENARIOS,
    LONG_SCENARIOS,
    episode_file_meta,
    generate_episodes,
    goals_by_category,
    max_turn_within,
    scene_for_episode,
    start_pose,
)
from aqf.sim.world import World, spl


@pytest.mark.parametrize("yaw", np.linspace(-3.1, 3.1, 9))
def test_habitat_rotation_round_trip(yaw):
    assert habitat_quat_to_yaw(yaw_to_habitat_quat(yaw)) == pytest.approx(yaw, abs=1e-9)


def test_episodes_round_trip_json_gz(tmp_path, sim_cfg):
    eps, worlds, stats = generate_episodes("door_obstacle", "shifted", 3, 0, sim_cfg)
    goals = goals_by_category(eps, worlds)
    path = tmp_path / "eps.json.gz"
    save_episodes(path, eps, goals, dict(episode_file_meta(sim_cfg, 0, stats), x=1))
    raw = json.loads(gzip.decompress(path.read_bytes()))
    e0 = raw["episodes"][0]
    assert {"episode_id", "scene_id", "start_position", "start_rotation", "object_category", "info"} <= set(e0)
    assert "geodesic_distance" in e0["info"] and goals_key(e0["scene_id"], "door") in raw["goals_by_category"]
    assert raw["goals_by_category"][goals_key(e0["scene_id"], "door")][0]["view_points"]
    loaded = load_episodes(path)
    assert loaded.episodes == eps and loaded.meta["x"] == 1
    assert loaded.meta["scene_config"]["min_room_side"] == sim_cfg.scene.min_room_side
    # the scene (with the scenario's obstacle) regenerates from the file alone
    for ep in loaded.episodes:
        assert scene_for_episode(ep, sim_cfg).geom_signature() == worlds[ep.scene_id].scene.geom_signature()


def test_bad_episode_files(tmp_path):
    with pytest.raises(EpisodeFileError, match="does not exist"):
        load_episodes(tmp_path / "nope.json.gz")
    bad = tmp_path / "bad.json.gz"
    bad.write_bytes(b"not gzip")
    with pytest.raises(EpisodeFileError, match="not valid gzipped JSON"):
        load_episodes(bad)
    bad.write_bytes(gzip.compress(b'{"foo": 1}'))
    with pytest.raises(EpisodeFileError, match="no 'episodes' list"):
        load_episodes(bad)
    bad.write_bytes(gzip.compress(b'{"episodes": [{"episode_id": 1}]}'))
    with pytest.raises(EpisodeFileError, match="episode 0 .* malformed"):
        load_episodes(bad)


def test_unknown_scenario_and_unreachable_goal(sim_cfg):
    with pytest.raises(ConfigError, match="unknown scenario 'fridge'"):
        generate_episodes("fridge", "train", 1, 0, sim_cfg)
    eps, worlds, _ = generate_episodes("objectnav", "train", 1, 0, sim_cfg)
    w = worlds[eps[0].scene_id]
    with pytest.raises(UnreachableGoalError):
        w.grid.plan(eps[0].start[:2], np.array([0]))  # the corner cell outside the walls


def _bearing_deg(start, yaw, target) -> float:
    d = np.asarray(target) - np.asarray(start)
    return float(np.degrees(np.arctan2(np.sin(np.arctan2(d[1], d[0]) - yaw), np.cos(np.arctan2(d[1], d[0]) - yaw))))


def _pixels(world, ep) -> dict[int, int]:
    """Frame pixels per object, read (as the labeler reads visibility) from the half-size segmentation."""
    seg = world.renderer().segmentation(*ep.start, downscale=2)
    ids, counts = np.unique(seg[seg >= 0], return_counts=True)
    return dict(zip(ids.tolist(), (4 * counts).tolist()))


def _scenario_geometry_ok(scenario, ep, world, rollout) -> bool:
    """Each scenario's defining geometry, checked from the scene itself (independently of the generator)."""
    s = np.asarray(ep.start[:2])
    goal = world.scene.objects[ep.closest_goal_object_id]
    frame = world.cfg.camera.width * world.cfg.camera.height
    if scenario == "fridge_far_target":
        # 4-8 m away, visible, centre projected into the outer quarter of the width on either side
        hfov = world.cfg.camera.hfov_deg + world.scene.visual.hfov_offset_deg
        u = 0.5 - 0.5 * np.tan(np.radians(_bearing_deg(s, ep.start[2], goal.center))) / np.tan(np.radians(hfov / 2))
        dist = np.linalg.norm(np.asarray(goal.center) - s)
        return (
            4.0 <= dist <= 8.0
            and (0.0 <= u <= 0.25 or 0.75 <= u <= 1.0)
            and _pixels(world, ep).get(goal.index, 0) >= 0.004 * frame
        )
    if scenario == "chair_turn_around":
        px = _pixels(world, ep)
        goal_px = sum(px.get(o.index, 0) for o in world.scene.objects_of("chair"))
        distractor = [
            o
            for o in world.scene.objects
            if o.category not in ("chair", "door")
            and px.get(o.index, 0) >= 0.03 * frame
            and abs(_bearing_deg(s, ep.start[2], o.center)) <= 30
        ]
        return goal_px <= 0.02 * frame and bool(distractor)
    if scenario == "table_sharp_turn":
        styles = world.scene.visual.room_styles
        restyled = [st.room for st in styles if st.domain != world.scene.domain]
        enters = any(world.scene.rooms[goal.room].contains(p) for p in rollout.poses[:, :2]) and not world.scene.rooms[
            goal.room
        ].contains(s)
        return (
            max_turn_within(rollout.path.points, 3.0) > 70.0
            and restyled == [goal.room]
            and enters
            and sum(_pixels(world, ep).get(o.index, 0) for o in world.scene.objects_of("table")) == 0
        )
    if scenario == "door_obstacle":
        obst = world.scene.objects[-1]
        near_door = np.linalg.norm(np.asarray(obst.center) - np.asarray(goal.center)) < 1.6
        t, owner = world.footprints.sweep(s, np.asarray(goal.center), world.cfg.robot.radius)
        path_near = (
            world.footprints.shape_distances(rollout.poses[:, :2])[:, world.footprints.owners() == obst.index].min()
            < 1.0
        )
        return near_door and owner == obst.index and path_near
    if scenario == "chair_turn_around_long":
        return abs(_bearing_deg(s, ep.start[2], goal.center)) > 135.0
    if scenario == "table_sharp_turn_long":
        return max_turn_within(rollout.path.points, 4.0) > 70.0
    if scenario == "fridge_far_target_long":
        return ep.geodesic_distance >= 6.0 and world.scene.room_at(s).index != goal.room
    raise AssertionError(scenario)


@pytest.mark.parametrize("domain", ["train", "shifted"])
@pytest.mark.parametrize("scenario", CLOSED_LOOP_SCENARIOS + LONG_SCENARIOS)
def test_expert_solves_scenarios_without_collision(scenario, domain, sim_cfg):
    n = 100
    eps, worlds, stats = generate_episodes(scenario, domain, n, 0, sim_cfg)
    assert len(eps) == n and stats.candidates >= n
    ok = geometry_ok = 0
    control_steps = []
    for ep in eps:
        w = worlds[ep.scene_id]
        r = run_expert(w, start_pose(ep), ep.object_category)
        ok += int(r.success and r.collisions == 0)
        geometry_ok += int(_scenario_geometry_ok(scenario, ep, w, r))
        assert 0.0 <= r.spl <= 1.0
        # 2 s executed per control step, then the stop call
        control_steps.append(np.ceil((len(r.poses) - 1) * sim_cfg.robot.sim_dt / 2.0) + 1)
    assert ok >= 0.99 * n, f"expert succeeded collision-free in {ok}/{n}"
    assert geometry_ok == n
    if scenario in CLOSED_LOOP_SCENARIOS:  # short, as the paper's episodes
        assert 4 <= np.median(control_steps) <= 12, np.median(control_steps)


def test_scenario_goal_categories_and_any_category(sim_cfg):
    eps, _, _ = generate_episodes("fridge_far_target", "train", 6, 3, sim_cfg)
    assert {e.object_category for e in eps} == {"fridge"}
    eps, _, _ = generate_episodes("fridge_far_target", "train", 12, 3, sim_cfg, any_category=True)
    assert len({e.object_category for e in eps}) >= 3
    eps, _, _ = generate_episodes("door_obstacle", "train", 4, 3, sim_cfg, any_category=True)
    assert {e.object_category for e in eps} == {"door"}


def test_a_scenario_that_cannot_meet_its_geometry_names_the_rejections(sim_cfg):
    import dataclasses

    from aqf.errors import AQFError

    # one candidate per episode is not enough for the sharp-turn geometry: the generator gives up
    # and says how many candidates it rejected, by reason
    strict = dataclasses.replace(sim_cfg, episode=dataclasses.replace(sim_cfg.episode, max_resamples=1))
    with pytest.raises(
        AQFError,
        match=r"'table_sharp_turn' produced only \d+/40 episodes after \d+ rejected "
        r"candidates \(\{'.*': \d+",
    ):
        generate_episodes("table_sharp_turn", "train", 40, 0, strict)


def test_restyled_room_is_drawn_with_the_other_domain(sim_cfg):
    eps, worlds, _ = generate_episodes("table_sharp_turn", "shifted", 1, 0, sim_cfg)
    ep = eps[0]
    scene = scene_for_episode(ep, sim_cfg)
    assert scene.visual.room_styles[0].domain == "train"
    from aqf.sim.domains import TRAIN

    assert scene.visual.room_styles[0].floor_texture in TRAIN.floor_textures
    plain = World(scene_for_episode(dataclasses_replace_edit(ep), sim_cfg), sim_cfg)
    goal = scene.objects[ep.closest_goal_object_id]
    c = scene.rooms[goal.room].center
    # from the target room's centre, the same view differs only by the restyle
    a = worlds[ep.scene_id].renderer().rgb(c[0], c[1], 0.0)
    b = plain.renderer().rgb(c[0], c[1], 0.0)
    assert scene.geom_signature() == plain.scene.geom_signature()
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5.0
    plain.close()


def dataclasses_replace_edit(ep):
    import dataclasses

    return dataclasses.replace(ep, scene_edit={})


def test_spl_and_success_rule(sim_cfg):
    eps, worlds, _ = generate_episodes("chair_turn_around", "train", 1, 1, sim_cfg)
    ep, w = eps[0], worlds[eps[0].scene_id]
    r = run_expert(w, start_pose(ep), ep.object_category)
    assert r.success and r.distance_to_goal <= sim_cfg.episode.success_distance
    assert r.spl == pytest.approx(spl(True, ep.geodesic_distance, r.path_length))
    assert not w.is_success(ep.object_category, ep.start[:2])
    assert spl(False, 3.0, 3.0) == 0.0 and spl(True, 3.0, 6.0) == 0.5


@pytest.mark.parametrize("probe", PROBES)
def test_probe_scenes(probe, sim_cfg):
    for domain in ("train", "shifted"):
        sc = build_probe(probe, domain, 0, sim_cfg.robot.radius)
        assert (
            sc == build_probe(probe, domain, 0, sim_cfg.robot.radius)
            or sc.geom_signature() == build_probe(probe, domain, 0, sim_cfg.robot.radius).geom_signature()
        )
        assert sc.forbidden and sc.regions and sc.views
        w = World(sc, sim_cfg)
        for v in sc.views:  # views are free and outside forbidden areas
            assert w.grid.is_free(v[:2])
            assert not any(point_in_polygon(np.array([v[:2]]), np.array(p))[0] for p in sc.forbidden)
        # every wall lies inside some forbidden polygon
        for wall in sc.walls:
            assert any(point_in_polygon(np.array([wall.center]), np.array(p))[0] for p in sc.forbidden)
        if probe == "bifurcation":
            assert {"left_branch", "right_branch"} <= set(sc.regions)
            right = np.array(sc.regions["right_branch"])
            assert right[:, 1].max() < 0 < np.array(sc.regions["left_branch"])[:, 1].min()
        if probe == "object_grounding":
            assert len([k for k in sc.regions if k.startswith("endpoint_")]) == len(sc.objects) >= 3
            assert len({o.category for o in sc.objects}) == len(sc.objects)
