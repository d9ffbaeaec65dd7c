"""``aqf sim render | rollout | episodes | bench``: the simulator's commands, registered by its package."""

from __future__ import annotations

import argparse
from pathlib import Path

from aqf.cli_args import (
    add_command_group,
    add_config_args,
    add_json_arg,
    bench_command,
    positive_float,
    positive_int,
    print_bench,
    seed_int,
)
from aqf.cli_args import config_from_args as _cfg
from aqf.errors import AQFError


def _add_source_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--scenario",
        help="closed-loop scenario (fridge_far_target, door_obstacle, chair_turn_around, table_sharp_turn, objectnav)",
    )
    g.add_argument("--probe", help="probe scene (bifurcation, object_grounding, hallway)")
    g.add_argument("--scene-index", type=int, help="plain apartment: index into the domain's layout seeds")
    p.add_argument("--domain", default="train", help="visual domain: train, shifted or randomized (default train)")
    p.add_argument("--seed", type=seed_int, default=None, help="generator seed (default: config seed)")


def _world_and_pose(args, cfg, index: int = 0):
    """The scene (and a start pose and goal category) the render/rollout commands act on."""
    from aqf.sim.domains import layout_seed
    from aqf.sim.layout import generate_apartment
    from aqf.sim.probes import build_probe
    from aqf.sim.robot import Pose
    from aqf.sim.scenarios import generate_episodes
    from aqf.sim.world import World

    seed = cfg.seed if args.seed is None else args.seed
    if args.probe:
        scene = build_probe(args.probe, args.domain, seed, cfg.sim.robot.radius)
        v = scene.views[index % len(scene.views)]
        return World(scene, cfg.sim), Pose(*v), None, None
    if args.scene_index is not None:
        scene = generate_apartment(
            layout_seed(args.domain, args.scene_index),
            args.domain,
            cfg.sim.scene,
            cfg.sim.robot.radius,
            cfg.sim.planner.clearance,
        )
        world = World(scene, cfg.sim)
        room = scene.rooms[0]
        c = room.center
        return world, Pose(float(c[0]), float(c[1]), 0.0), None, None
    eps, worlds, _ = generate_episodes(args.scenario or "fridge_far_target", args.domain, index + 1, seed, cfg.sim)
    ep = eps[index]
    return worlds[ep.scene_id], Pose(*ep.start), ep.object_category, ep


def _validate_source(args) -> None:
    """Checks scene-source names before anything is written."""
    from aqf.sim.domains import get_domain
    from aqf.sim.probes import check_probe
    from aqf.sim.scenarios import check_scenario

    get_domain(args.domain)
    if getattr(args, "probe", None):
        check_probe(args.probe)
    if getattr(args, "scenario", None):
        check_scenario(args.scenario)


def cmd_sim_render(args) -> int:
    from aqf.io import ensure_writable_dir
    from aqf.plotting import save_png
    from aqf.sim.topdown import draw_scene

    cfg = _cfg(args)
    _validate_source(args)
    out = ensure_writable_dir(args.out)
    world, pose, category, ep = _world_and_pose(args, cfg)
    rgb = world.renderer(seed=cfg.seed).rgb(pose.x, pose.y, pose.yaw)
    vps = world.goals(category).view_points if category else None
    path = world.plan_to_goal(pose.xy, category).points if category else None
    cv = draw_scene(
        world.scene, view_points=vps, path=path, robot=(pose.x, pose.y, pose.yaw), robot_radius=cfg.sim.robot.radius
    )
    save_png(rgb, out / "view.png")
    save_png(cv.array(), out / "map.png")
    if args.segmentation:
        import numpy as np

        seg = world.renderer().segmentation(pose.x, pose.y, pose.yaw)
        rng = np.random.default_rng(0)
        lut = rng.integers(40, 255, (len(world.scene.objects) + 1, 3)).astype(np.uint8)
        lut[-1] = 0
        save_png(lut[seg], out / "segmentation.png")
    world.close()
    print(f"wrote {out / 'view.png'} and {out / 'map.png'} ({world.scene.name})")
    return 0


def cmd_sim_episodes(args) -> int:
    from tqdm import tqdm

    from aqf.io import ensure_writable_dir
    from aqf.sim.episodes import save_episodes
    from aqf.sim.scenarios import episode_file_meta, generate_episodes, goals_by_category

    cfg = _cfg(args)
    _validate_source(args)
    if not str(args.out).endswith(".json.gz"):
        raise AQFError(f"output '{args.out}' must end in .json.gz")
    ensure_writable_dir(Path(args.out).parent)
    seed = cfg.seed if args.seed is None else args.seed
    with tqdm(total=args.episodes, desc=f"{args.scenario}/{args.domain}", unit="ep") as bar:
        eps, worlds, stats = generate_episodes(
            args.scenario, args.domain, args.episodes, seed, cfg.sim, progress=bar.update
        )
    save_episodes(args.out, eps, goals_by_category(eps, worlds), episode_file_meta(cfg.sim, seed, stats))
    print(
        f"wrote {len(eps)} episodes to {args.out} ({stats.scenes} scenes, {stats.rejected} candidates rejected:"
        f" {stats.reasons})"
    )
    return 0


def cmd_sim_record(args) -> int:
    from tqdm import tqdm

    from aqf.data.habitat_record import record_habitat
    from aqf.sim.scenarios import check_scenario

    cfg = _cfg(args)
    check_scenario(args.scenario)
    seed = cfg.seed if args.seed is None else args.seed
    with tqdm(total=args.episodes, desc=f"record {args.scenario}/{args.domain}", unit="ep") as bar:
        s = record_habitat(
            args.out,
            cfg,
            args.scenario,
            args.domain,
            args.episodes,
            seed,
            step_dt=args.step_dt,
            split=args.split,
            poses_json=args.poses_json,
            force=args.force,
            progress=bar.update,
        )
    print(
        f"wrote {s['episodes']} recordings in {s['scenes']} scenes ({s['steps']} steps every {s['step_dt']} s) to "
        f"{args.out}; import with: aqf data import-habitat {args.out} --step-dt {s['step_dt']} --out DATASET"
    )
    return 0


def cmd_sim_rollout(args) -> int:
    from tqdm import tqdm

    from aqf.io import ensure_writable_dir
    from aqf.sim.rollout import render_rollout
    from aqf.sim.scenarios import generate_episodes

    cfg = _cfg(args)
    _validate_source(args)
    out = ensure_writable_dir(args.out)
    seed = cfg.seed if args.seed is None else args.seed
    eps, worlds, stats = generate_episodes(args.scenario, args.domain, args.episodes, seed, cfg.sim)
    rows = []
    for ep in tqdm(eps, desc="rollouts", unit="ep"):
        path = out / f"{ep.episode_id}.{args.format}"
        r = render_rollout(worlds[ep.scene_id], ep, path, every=args.every)
        rows.append(
            {
                "episode_id": ep.episode_id,
                "file": path.name,
                "success": r.success,
                "spl": r.spl,
                "collisions": r.collisions,
                "path_length": r.path_length,
                "geodesic_distance": ep.geodesic_distance,
            }
        )
        worlds[ep.scene_id].close()
    for row in rows:
        print(
            f"{row['episode_id']}: success={row['success']} spl={row['spl']:.3f} "
            f"collisions={row['collisions']} -> {row['file']}"
        )
    return 0


def _print_bench(res: dict) -> None:
    from aqf.sim.bench import TARGETS

    print_bench(res, TARGETS)


def cmd_sim_bench(args) -> int:
    from aqf.sim.bench import TARGETS, run_bench

    cfg = _cfg(args)
    return bench_command(
        args, TARGETS, lambda: run_bench(cfg.sim, frames=args.frames, scenes=args.scenes, seed=cfg.seed)
    )


def register(sub) -> None:
    ssub = add_command_group(sub, "sim", "the MuJoCo ObjectNav simulator: render, rollout, episodes, record, bench")
    s = ssub.add_parser("render", help="first-person PNG and top-down map of a scene or episode")
    add_config_args(s)
    _add_source_args(s)
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--segmentation", action="store_true", help="also write the object segmentation")
    s.set_defaults(func=cmd_sim_render)
    s = ssub.add_parser("rollout", help="expert rollouts to GIF/MP4, camera view beside the map")
    add_config_args(s)
    s.add_argument("--scenario", required=True, help="scenario name")
    s.add_argument("--domain", default="train")
    s.add_argument("--seed", type=seed_int, default=None)
    s.add_argument("--episodes", type=positive_int, default=1)
    s.add_argument("--format", choices=["gif", "mp4"], default="gif")
    s.add_argument("--every", type=positive_int, default=4, help="render every Nth simulation step")
    s.add_argument("--out", required=True, help="output directory")
    s.set_defaults(func=cmd_sim_rollout)
    s = ssub.add_parser("episodes", help="generate ObjectNav episodes to a Habitat-style json.gz")
    add_config_args(s)
    s.add_argument("--scenario", required=True)
    s.add_argument("--domain", default="train")
    s.add_argument("--seed", type=seed_int, default=None)
    s.add_argument("--episodes", type=positive_int, default=10)
    s.add_argument("--out", required=True, help="output file (.json.gz)")
    s.set_defaults(func=cmd_sim_episodes)
    s = ssub.add_parser("record", help="expert recordings in HM3D's Habitat layout (what import-habitat reads)")
    add_config_args(s)
    s.add_argument("--scenario", default="objectnav", help="scenario name (default objectnav)")
    s.add_argument("--domain", default="train")
    s.add_argument("--seed", type=seed_int, default=None)
    s.add_argument("--episodes", type=positive_int, default=4)
    s.add_argument("--split", default="train", help="name of the top-level <split>.json.gz (default train)")
    s.add_argument("--step-dt", type=positive_float, default=0.5, help="seconds between recorded steps (default 0.5)")
    s.add_argument("--poses-json", action="store_true", help="also write poses.json (times, geodesic distances)")
    s.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    s.add_argument("--out", required=True, help="output folder")
    s.set_defaults(func=cmd_sim_record)
    s = ssub.add_parser("bench", help="measure render FPS, collision checks, planning and scene build")
    add_config_args(s)
    add_json_arg(s, "runs/bench/sim_bench.json")
    s.add_argument("--frames", type=positive_int, default=300)
    s.add_argument("--scenes", type=positive_int, default=10)
    s.set_defaults(func=cmd_sim_bench)
