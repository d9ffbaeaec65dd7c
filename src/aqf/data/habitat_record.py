"""Recordings in the Habitat layout that ``aqf data import-habitat`` reads (``aqf sim record``).

Written from our simulator: the expert drives each episode of a scenario, and every ``step_dt``
seconds its agent state (Habitat frame) and the rendered frame are kept. The layout is HM3D's::

    OUT/<split>.json.gz                         top-level file, no episodes (as HM3D ships it)
    OUT/content/<scene>.json.gz                 the scene's episodes, ids "0", "1", ... restarting per
                                                file (as Habitat's loader numbers them), each with a
                                                ``reference_replay`` of agent states (Habitat-Web style)
    OUT/trajectories/<scene>/<episode_id>/rgb/000000.png ...   one frame per replay step
    OUT/trajectories/<scene>/<episode_id>/poses.json           only with ``poses_json`` (adds time_s
                                                               and geodesic_distance)

For real Habitat data, the same layout comes from habitat-sim (a sketch; ``env`` a
``habitat.Env`` on the HM3D ObjectNav config, ``follower`` a ``ShortestPathFollower``)::

    obs = env.reset(); ep = env.current_episode; states = []
    while not env.episode_over:
        s = env.sim.get_agent_state()
        states.append({"action": a, "agent_state": {"position": s.position.tolist(),
                       "rotation": [s.rotation.x, s.rotation.y, s.rotation.z, s.rotation.w]}})
        Image.fromarray(obs["rgb"]).save(f"{out}/trajectories/{scene}/{ep.episode_id}/rgb/{len(states)-1:06d}.png")
        a = follower.get_next_action(goal); obs = env.step(a)
    # then write the episode, with "reference_replay": states, into content/<scene>.json.gz
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from aqf.data.habitat_import import scene_key
from aqf.errors import AQFError, ConfigError
from aqf.io import atomic_write_json
from aqf.sim.episodes import episodes_to_json, to_habitat_position, yaw_to_habitat_quat


def record_habitat(
    out: str | Path,
    cfg,
    scenario: str = "objectnav",
    domain: str = "train",
    episodes: int = 4,
    seed: int = 0,
    step_dt: float = 0.5,
    split: str = "train",
    poses_json: bool = False,
    force: bool = False,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Records ``episodes`` expert episodes of ``scenario`` into ``out``; returns a summary. The folder
    is built beside ``out`` and moved into place at the end (a non-empty ``out`` needs ``force``)."""
    from PIL import Image

    from aqf.sim.expert import run_expert
    from aqf.sim.robot import Pose
    from aqf.sim.scenarios import generate_episodes, goals_by_category

    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
        raise AQFError(f"output '{out}' exists and is not an empty folder; pass --force to replace it")
    stride = step_dt / cfg.sim.robot.sim_dt
    if step_dt <= 0 or abs(stride - round(stride)) > 1e-6:
        raise ConfigError(f"step_dt {step_dt} must be a positive multiple of sim.robot.sim_dt {cfg.sim.robot.sim_dt}")
    stride = int(round(stride))
    eps, worlds, _ = generate_episodes(scenario, domain, int(episodes), int(seed), cfg.sim)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    by_scene: dict[str, list] = {}
    steps = 0
    try:
        for ep in eps:
            by_scene.setdefault(scene_key(ep.scene_id), []).append(ep)
        for sk, scene_eps in by_scene.items():
            content, goals = [], {}
            for local_id, ep in enumerate(scene_eps):
                w = worlds[ep.scene_id]
                roll = run_expert(w, Pose(*ep.start), ep.object_category)
                idx = list(range(0, len(roll.poses), stride))
                if idx[-1] != len(roll.poses) - 1:
                    idx.append(len(roll.poses) - 1)  # the final pose: where the expert stops
                poses = roll.poses[idx]
                folder = tmp / "trajectories" / sk / str(local_id)
                (folder / "rgb").mkdir(parents=True)
                renderer = w.renderer(seed=int(seed))
                for i, p in enumerate(poses):
                    rgb = renderer.rgb(*p, rng=np.random.default_rng([int(seed), local_id, i]))
                    Image.fromarray(rgb).save(folder / "rgb" / f"{i:06d}.png")
                states = [
                    {
                        "action": "STOP" if i == len(poses) - 1 else "MOVE",
                        "agent_state": {
                            "position": to_habitat_position(p[0], p[1]),
                            "rotation": yaw_to_habitat_quat(p[2]),
                        },
                    }
                    for i, p in enumerate(poses)
                ]
                if poses_json:
                    geo = w.grid.distances_at(w.goals(ep.object_category).field, poses[:, :2])
                    times = np.asarray(idx, dtype=np.float64) * cfg.sim.robot.sim_dt
                    (folder / "poses.json").write_text(
                        json.dumps(
                            {
                                "position": [s["agent_state"]["position"] for s in states],
                                "rotation": [s["agent_state"]["rotation"] for s in states],
                                "time_s": times.tolist(),
                                "geodesic_distance": geo.tolist(),
                            }
                        )
                    )
                renumbered = dataclasses.replace(ep, episode_id=str(local_id))
                entry = episodes_to_json([renumbered], {})["episodes"][0]
                entry["reference_replay"] = states
                content.append(entry)
                goals.update(goals_by_category([ep], worlds))
                steps += len(poses)
                if progress:
                    progress(1)
            atomic_write_json(
                tmp / "content" / f"{sk}.json.gz", {"episodes": content, "goals_by_category": goals}, indent=None
            )
        top = episodes_to_json([], {}, {"recorded_by": "aqf sim record", "step_dt": step_dt, "scenario": scenario})
        atomic_write_json(tmp / f"{split}.json.gz", top, indent=None)
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        for w in worlds.values():
            w.close()
    return {"episodes": len(eps), "scenes": len(by_scene), "steps": steps, "step_dt": step_dt, "out": str(out)}
