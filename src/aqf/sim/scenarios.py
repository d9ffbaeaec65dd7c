"""Closed-loop test scenarios (the paper's four) as seeded generators of ObjectNav episodes.

The four headline scenarios follow the paper's descriptions and are short and visually grounded
(its raw counts: about 3-9 control steps per episode); their geometry lives in
:mod:`aqf.sim.scenario_geometry`:

* ``fridge_far_target`` — the fridge visible at the start, 4-8 m away, its centre in the outer 25% of
  the image width (a distant target near the edge of the field of view).
* ``door_obstacle`` — find the door: an obstacle stands 0.9-1.3 m in front of the goal doorway,
  blocks the straight line from the start, and the expert's path passes within 0.8 m of it.
* ``chair_turn_around`` — the chair behind the start or barely visible (<= 2% of the pixels) while a
  salient distractor (>= 3% of the pixels, within 30 degrees of the heading) is in view ahead.
* ``table_sharp_turn`` — the table around a corner (out of sight, the path turns > 70 degrees within
  3 m) in another room whose floor, walls and light come from the other visual domain, entered
  through a doorway (a sharp turn after an abrupt visual transition).

The long ObjectNav versions of earlier releases stay as extra scenarios, outside the headline tables:
``fridge_far_target_long`` (geodesic >= 6 m, goal in another room), ``chair_turn_around_long`` (goal
bearing > 135 degrees), ``table_sharp_turn_long`` (goal out of sight, path turns > 70 degrees within
4 m); ``objectnav`` is any category from any reachable start.

Each generator walks a deterministic sequence of layout seeds of the requested domain, rejects
candidate starts that miss the scenario's geometry or whose goal is unreachable, and reports how many
it rejected and why. ``category=None`` keeps the scenario's own goal (fridge, door, chair, table);
training splits pass ``any_category=True`` to draw episodes with the same geometry for every category.
Everything is a pure function of (scenario, domain, n, seed, config).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from aqf.errors import AQFError, ConfigError, UnreachableGoalError, check_choice
from aqf.sim import scenario_geometry as geom
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.domains import get_domain, layout_seed, room_style
from aqf.sim.episodes import ObjectNavEpisode, goal_entries, goals_key
from aqf.sim.geometry import densify_polyline, wrap_angle
from aqf.sim.layout import generate_apartment
from aqf.sim.objects import SceneObject, build_object
from aqf.sim.robot import Pose
from aqf.sim.scenario_geometry import max_turn_within
from aqf.sim.scene import SceneSpec
from aqf.sim.world import World

CLOSED_LOOP_SCENARIOS = ("fridge_far_target", "door_obstacle", "chair_turn_around", "table_sharp_turn")
LONG_SCENARIOS = ("fridge_far_target_long", "chair_turn_around_long", "table_sharp_turn_long")
SCENARIOS = CLOSED_LOOP_SCENARIOS + LONG_SCENARIOS + ("objectnav",)
SCENARIO_GOAL = {
    "fridge_far_target": "fridge",
    "door_obstacle": "door",
    "chair_turn_around": "chair",
    "table_sharp_turn": "table",
    "fridge_far_target_long": "fridge",
    "chair_turn_around_long": "chair",
    "table_sharp_turn_long": "table",
}
SHARP_TURN_DEG, SHARP_TURN_WITHIN_M = 70.0, 4.0
TURN_AROUND_DEG = 135.0
FAR_TARGET_M = 6.0


def check_scenario(name: str) -> str:
    return check_choice("scenario", name, SCENARIOS)


@dataclass
class GenerationStats:
    scenes: int = 0
    candidates: int = 0
    rejected: int = 0
    unreachable: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        self.rejected += 1
        self.reasons[reason] = self.reasons.get(reason, 0) + 1


def scene_id_for(scene: SceneSpec) -> str:
    return f"aqf/{scene.name}.scene"


def apply_scene_edit(scene: SceneSpec, edit: dict) -> SceneSpec:
    """Returns a copy of ``scene`` with a scenario's additions (``add_object``) applied."""
    if not edit:
        return scene
    spec = copy.deepcopy(scene)
    spec._fp = None
    restyle = edit.get("restyle_room")
    if restyle:
        room = int(restyle["room"])
        if not 0 <= room < len(spec.rooms):
            raise AQFError(f"scene edit restyles room {room}, but '{scene.name}' has {len(spec.rooms)} rooms")
        style = room_style(room, str(restyle["domain"]), int(restyle["seed"]))
        spec.visual = dataclasses.replace(spec.visual, room_styles=spec.visual.room_styles + (style,))
    add = edit.get("add_object")
    if add:
        rng = np.random.default_rng(int(add["shape_seed"]))
        parts, fp, size = build_object(add["category"], int(add["variant"]), add["rgb"], rng)
        spec.objects.append(
            SceneObject(
                index=len(spec.objects),
                category=add["category"],
                variant=int(add["variant"]),
                color=add["color"],
                center=tuple(add["center"]),
                yaw=float(add["yaw"]),
                size=size,
                parts=parts,
                footprint=fp,
                room=int(add.get("room", -1)),
            )
        )
    spec.name = f"{scene.name}-{edit['tag']}"
    return spec


def scene_for_episode(ep: ObjectNavEpisode, cfg: SimConfig) -> SceneSpec:
    base = generate_apartment(ep.scene_seed, ep.domain, cfg.scene, cfg.robot.radius, cfg.planner.clearance)
    return apply_scene_edit(base, ep.scene_edit)


def _sample_start(world: World, rng, goal_field: np.ndarray) -> np.ndarray | None:
    free = np.nonzero(world.grid.free_plan & np.isfinite(goal_field))[0]
    if len(free) == 0:
        return None
    c = free[int(rng.integers(len(free)))]
    return world.grid.centers[c] + rng.uniform(-0.3, 0.3, 2) * world.grid.cell


def _bearing(start: np.ndarray, yaw: float, target) -> float:
    d = np.asarray(target) - start
    return float(abs(wrap_angle(np.arctan2(d[1], d[0]) - yaw)))


def _make_episode(
    world: World, scenario: str, idx: int, start: np.ndarray, yaw: float, category: str, edit: dict | None = None
) -> ObjectNavEpisode:
    geo = world.distance_to_goal(category, start)
    goal = world.closest_goal_object(category, start)
    obj = world.scene.objects[goal]
    return ObjectNavEpisode(
        episode_id=f"{scenario}-{world.scene.domain}-{idx:05d}",
        scene_id=scene_id_for(world.scene),
        scenario=scenario,
        domain=world.scene.domain,
        scene_seed=world.scene.seed,
        start=(float(start[0]), float(start[1]), float(wrap_angle(yaw))),
        object_category=category,
        geodesic_distance=float(geo),
        euclidean_distance=float(np.linalg.norm(np.asarray(obj.center) - start)),
        closest_goal_object_id=int(goal),
        scene_edit=dict(edit or {}),
    )


# --------------------------------------------------------------------------- per-scenario candidates
def _cand_generic(world, rng, stats, category) -> tuple | None:
    goals = world.goals(category)
    if not goals.object_ids:
        stats.reject("no reachable goal instance")
        return None
    start = _sample_start(world, rng, goals.field)
    if start is None:
        stats.reject("no free start")
        return None
    if world.distance_to_goal(category, start) < world.cfg.episode.min_geodesic:
        stats.reject("start too close")
        return None
    return start, float(rng.uniform(-np.pi, np.pi)), None


def _cand_far(world, rng, stats, category):
    got = _cand_generic(world, rng, stats, category)
    if got is None:
        return None
    start, yaw, _ = got
    goal = world.scene.objects[world.closest_goal_object(category, start)]
    room = world.scene.room_at(start)
    if world.distance_to_goal(category, start) < FAR_TARGET_M or room is None or room.index == goal.room:
        stats.reject("target not far")
        return None
    return start, yaw, None


def _cand_turn_around(world, rng, stats, category):
    got = _cand_generic(world, rng, stats, category)
    if got is None:
        return None
    start, _, _ = got
    if world.distance_to_goal(category, start) > 6.0:
        stats.reject("target too far for a turn-around")
        return None
    goal = world.scene.objects[world.closest_goal_object(category, start)]
    d = np.asarray(goal.center) - start
    yaw = float(np.arctan2(d[1], d[0]) + np.pi + rng.uniform(-np.deg2rad(25), np.deg2rad(25)))
    return start, yaw, None


def _cand_sharp_turn(world, rng, stats, category):
    got = _cand_generic(world, rng, stats, category)
    if got is None:
        return None
    start, _, _ = got
    goal = world.scene.objects[world.closest_goal_object(category, start)]
    _, owner = world.footprints.first_hits(start[None], np.asarray(goal.center)[None])
    if owner[0] == goal.index:
        stats.reject("target visible from the start")
        return None
    path = geom.planned_path(world, stats, start, category)
    if path is None:
        return None
    if max_turn_within(path, SHARP_TURN_WITHIN_M) <= SHARP_TURN_DEG:
        stats.reject("no sharp turn")
        return None
    first = path[1] - path[0]
    return start, float(np.arctan2(first[1], first[0])), None


def _cand_door_obstacle(world, rng, stats, category):
    scene = world.scene
    if not scene.doors:
        stats.reject("no doorway")
        return None
    door = scene.doors[int(rng.integers(len(scene.doors)))]
    normal = np.array([1.0, 0.0]) if door.axis == "y" else np.array([0.0, 1.0])
    tangent = np.array([-normal[1], normal[0]])
    side = 1.0 if rng.random() < 0.5 else -1.0
    c = np.asarray(door.center)
    dom = get_domain(scene.domain)
    cat = ["plant", "chair", "cabinet"][int(rng.integers(3))]
    col = dom.palette[int(rng.integers(len(dom.palette)))]
    center = c + side * normal * rng.uniform(0.9, 1.3) + tangent * rng.uniform(-0.25, 0.25)
    edit = {
        "tag": f"door{door.index}-obs{int(rng.integers(1 << 30))}",
        "add_object": {
            "category": cat,
            "variant": int(rng.choice(dom.object_variants)),
            "color": col[0],
            "rgb": list(col[1]),
            "center": [float(center[0]), float(center[1])],
            "yaw": float(np.arctan2(side * normal[1], side * normal[0])),
            "shape_seed": int(rng.integers(1 << 30)),
            "room": -1,
            "door": door.index,
        },
    }
    edited = apply_scene_edit(scene, edit)
    new_obj = edited.objects[-1]
    fp_before = scene.footprints()
    pts = np.vstack([np.asarray(s.center) for s in new_obj.world_shapes()])
    if (fp_before.distance(pts) < 0.3).any():
        stats.reject("obstacle overlaps the scene")
        return None
    w2 = World(edited, world.cfg)
    goals = w2.goals(category)
    if door.object_index not in goals.object_ids:
        stats.reject("goal door unreachable with obstacle")
        return None
    # start 3.5-6 m away on the obstacle's side, straight line to the door blocked by the obstacle
    # (2.5-5 m before the short scenarios: the oracle's median episode was 3 control steps)
    for _ in range(20):
        ang = np.arctan2(side * normal[1], side * normal[0]) + rng.uniform(-0.6, 0.6)
        start = c + np.array([np.cos(ang), np.sin(ang)]) * rng.uniform(3.5, 6.0)
        if not w2.grid.is_free(start, plan=True) or not np.isfinite(w2.distance_to_goal(category, start)):
            continue
        if w2.closest_goal_object(category, start) != door.object_index:
            continue
        t, owner = w2.footprints.sweep(start, c, w2.cfg.robot.radius)
        if t < 1.0 and owner == new_obj.index and _path_passes(w2, start, category, new_obj.index, 0.8):
            d = c - start
            yaw = float(np.arctan2(d[1], d[0]) + rng.uniform(-0.3, 0.3))
            return start, yaw, (edit, w2)
    stats.reject("no start whose straight line the obstacle blocks")
    return None


def _path_passes(world: World, start: np.ndarray, category: str, owner: int, within: float) -> bool:
    """True if the planned path to the goal comes within ``within`` metres of object ``owner``."""
    try:
        pts = world.plan_to_goal(start, category).points
    except UnreachableGoalError:
        return False
    dense = densify_polyline(pts, 0.05)
    d = world.footprints.shape_distances(dense)[:, world.footprints.owners() == owner]
    return bool(d.size) and float(d.min()) < within


_CANDIDATES: dict[str, Callable] = {
    "fridge_far_target": geom.candidate_far_visible,
    "door_obstacle": _cand_door_obstacle,
    "chair_turn_around": geom.candidate_turn_around,
    "table_sharp_turn": geom.candidate_sharp_turn,
    "fridge_far_target_long": _cand_far,
    "chair_turn_around_long": _cand_turn_around,
    "table_sharp_turn_long": _cand_sharp_turn,
}
# salts of the earlier scenario names are kept, so the long scenarios draw the episodes they always drew
_SALT = {
    "fridge_far_target_long": 0,
    "door_obstacle": 1,
    "chair_turn_around_long": 2,
    "table_sharp_turn_long": 3,
    "objectnav": 4,
    "fridge_far_target": 5,
    "chair_turn_around": 6,
    "table_sharp_turn": 7,
}


def scene_seeds(scenario: str, domain: str, seed: int) -> Iterator[int]:
    """Layout seeds a scenario generator visits, in order (disjoint between domains by parity)."""
    k = 0
    while True:
        yield layout_seed(domain, (int(seed) * 16 + _SALT[scenario]) * 100_000 + k)
        k += 1


def generate_episodes(
    scenario: str,
    domain: str,
    n: int,
    seed: int,
    cfg: SimConfig,
    per_scene: int = 4,
    tries_per_scene: int = 40,
    progress: Callable[[int], None] | None = None,
    any_category: bool = False,
) -> tuple[list[ObjectNavEpisode], dict[str, World], GenerationStats]:
    """``n`` episodes of ``scenario`` in ``domain``; returns episodes, their worlds (by scene_id) and stats.

    ``any_category``: draw each candidate's goal category from the scene (the scenario's geometry
    with any target, as training splits use it); ``door_obstacle`` always targets the door."""
    stats = GenerationStats()
    episodes: list[ObjectNavEpisode] = []
    worlds: dict[str, World] = {}
    for ep, world in iter_episodes(
        scenario, domain, n, seed, cfg, stats, per_scene, tries_per_scene, any_category, close_finished=False
    ):
        episodes.append(ep)
        worlds[ep.scene_id] = world
        if progress:
            progress(1)
    return episodes, worlds, stats


def iter_episodes(
    scenario: str,
    domain: str,
    n: int,
    seed: int,
    cfg: SimConfig,
    stats: GenerationStats,
    per_scene: int = 4,
    tries_per_scene: int = 40,
    any_category: bool = False,
    close_finished: bool = True,
) -> Iterator[tuple[ObjectNavEpisode, World]]:
    """The episodes of :func:`generate_episodes`, one at a time, with the world each one lives in;
    ``stats`` accumulates as they come.

    With ``close_finished`` the worlds of a layout are closed when the generator moves on to the next
    layout (use each yielded world before asking for the next episode), so memory does not grow with
    ``n``; otherwise every world stays open for the caller."""
    check_scenario(scenario)
    get_domain(domain)
    if n < 0:
        raise ConfigError(f"number of episodes must be >= 0, got {n}")
    cand_fn = _CANDIDATES.get(scenario)
    limit = cfg.episode.max_resamples * max(1, n)
    made = 0
    for sseed in scene_seeds(scenario, domain, seed):
        if made >= n:
            break
        if stats.candidates > limit:
            raise AQFError(
                f"scenario '{scenario}' produced only {made}/{n} episodes after "
                f"{stats.rejected} rejected candidates ({stats.reasons})"
            )
        scene = generate_apartment(sseed, domain, cfg.scene, cfg.robot.radius, cfg.planner.clearance)
        world = World(scene, cfg)
        stats.scenes += 1
        rng = np.random.default_rng([int(seed), int(sseed), _SALT[scenario]])
        layout_worlds: dict[str, World] = {scene_id_for(scene): world}  # the layout and its edited copies
        accepted = 0
        for _ in range(tries_per_scene):
            if accepted >= per_scene or made >= n:
                break
            stats.candidates += 1
            if scenario == "objectnav" or (any_category and scenario != "door_obstacle"):
                category = scene.categories()[int(rng.integers(len(scene.categories())))]
            else:
                category = SCENARIO_GOAL[scenario]
            got = (
                _cand_generic(world, rng, stats, category) if cand_fn is None else cand_fn(world, rng, stats, category)
            )
            if got is None:
                continue
            start, yaw, extra = got
            w = world
            edit = None
            if isinstance(extra, tuple):
                edit, w = extra
            elif isinstance(extra, dict):  # a visual-only edit: same geometry, new look
                edit = extra
                key = scene_id_for(apply_scene_edit(scene, edit))
                w = layout_worlds.get(key) or World(apply_scene_edit(scene, edit), cfg)
            layout_worlds.setdefault(scene_id_for(w.scene), w)
            try:
                w.plan_to_goal(start, category)
            except UnreachableGoalError:
                stats.unreachable += 1
                stats.reject("goal unreachable")
                continue
            ep = _make_episode(w, scenario, made, start, yaw, category, edit)
            layout_worlds[ep.scene_id] = w
            made += 1
            accepted += 1
            yield ep, w
        if close_finished:
            for w in {id(w): w for w in layout_worlds.values()}.values():
                w.close()


def goals_by_category(episodes: list[ObjectNavEpisode], worlds: dict[str, World]) -> dict[str, list[dict]]:
    """The ``goals_by_category`` block of an episode file: view points of every goal instance."""
    goals: dict[str, list[dict]] = {}
    for ep in episodes:
        key = goals_key(ep.scene_id, ep.object_category)
        if key not in goals:
            w = worlds[ep.scene_id]
            goals[key] = goal_entries(
                ep.scene_id,
                ep.object_category,
                w.scene.objects_of(ep.object_category),
                w.goals(ep.object_category).view_points,
            )
    return goals


def episode_file_meta(cfg: SimConfig, seed: int, stats: GenerationStats) -> dict:
    """What an episode file records so that its scenes regenerate (see :func:`scene_for_episode`)."""
    return {
        "scene_config": dataclasses.asdict(cfg.scene),
        "robot_radius": cfg.robot.radius,
        "clearance": cfg.planner.clearance,
        "generator_seed": int(seed),
        "stats": vars(stats),
    }


def start_pose(ep: ObjectNavEpisode) -> Pose:
    return Pose(*ep.start)
