"""ObjectNav episodes and their Habitat-style ``json.gz`` files.

Layout (as Habitat's ``ObjectNavDatasetV1``): a top-level ``episodes`` list with ``episode_id``,
``scene_id``, ``start_position`` [x, y, z] and ``start_rotation`` [x, y, z, w] (y up, the agent
faces -z at identity), ``object_category``, ``info.geodesic_distance`` / ``euclidean_distance`` /
``closest_goal_object_id`` and an empty ``goals`` list; goals live in ``goals_by_category`` under
``"{basename(scene_id)}_{category}"`` with ``object_id``, ``position`` and ``view_points``
(``agent_state.position``). The extra ``aqf`` blocks carry what regenerates our procedural scenes.

Frame mapping: our world is z-up with yaw measured from +x. Habitat position = (x, height, -y);
Habitat yaw about +y = our yaw - pi/2.
"""

from __future__ import annotations

import gzip
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from aqf.errors import EpisodeFileError
from aqf.io import atomic_write_json
from aqf.sim.objects import CATEGORIES


@dataclass
class ObjectNavEpisode:
    episode_id: str
    scene_id: str
    scenario: str
    domain: str
    scene_seed: int
    start: tuple[float, float, float]  # (x, y, yaw) in our world frame
    object_category: str
    geodesic_distance: float
    euclidean_distance: float
    closest_goal_object_id: int
    scene_edit: dict = field(default_factory=dict)  # scenario-specific scene additions (regeneration)


def to_habitat_position(x: float, y: float, height: float = 0.0) -> list[float]:
    return [float(x), float(height), float(-y)]


def from_habitat_position(p) -> tuple[float, float]:
    return float(p[0]), float(-p[2])


def yaw_to_habitat_quat(yaw: float) -> list[float]:
    phi = yaw - np.pi / 2
    return [0.0, float(np.sin(phi / 2)), 0.0, float(np.cos(phi / 2))]


def habitat_quat_to_yaw(q) -> float:
    x, y, z, w = (float(v) for v in q)
    phi = 2.0 * np.arctan2(y, w)
    return float(np.arctan2(np.sin(phi + np.pi / 2), np.cos(phi + np.pi / 2)))


def goals_key(scene_id: str, category: str) -> str:
    return f"{os.path.basename(scene_id)}_{category}"


def episodes_to_json(
    episodes: list[ObjectNavEpisode], goals_by_category: dict[str, list[dict]], meta: dict | None = None
) -> dict:
    out = []
    for ep in episodes:
        out.append(
            {
                "episode_id": ep.episode_id,
                "scene_id": ep.scene_id,
                "start_position": to_habitat_position(ep.start[0], ep.start[1]),
                "start_rotation": yaw_to_habitat_quat(ep.start[2]),
                "object_category": ep.object_category,
                "info": {
                    "geodesic_distance": ep.geodesic_distance,
                    "euclidean_distance": ep.euclidean_distance,
                    "closest_goal_object_id": ep.closest_goal_object_id,
                },
                "goals": [],
                "start_room": None,
                "shortest_paths": None,
                "aqf": {
                    "scenario": ep.scenario,
                    "domain": ep.domain,
                    "scene_seed": ep.scene_seed,
                    "start_yaw": ep.start[2],
                    "scene_edit": ep.scene_edit,
                },
            }
        )
    return {
        "episodes": out,
        "goals_by_category": goals_by_category,
        "category_to_task_category_id": {c: i for i, c in enumerate(CATEGORIES)},
        "category_to_scene_annotation_category_id": {c: i for i, c in enumerate(CATEGORIES)},
        "aqf": dict(meta or {}, format_version=1),
    }


def goal_entries(scene_id: str, category: str, objects: list, view_points: dict[int, np.ndarray]) -> list[dict]:
    """``goals_by_category`` entries for one scene and category."""
    entries = []
    for obj in objects:
        vps = view_points.get(obj.index, np.zeros((0, 2)))
        entries.append(
            {
                "object_id": int(obj.index),
                "object_name": f"{category}_{obj.index}",
                "object_category": category,
                "position": to_habitat_position(obj.center[0], obj.center[1], obj.size[2] / 2),
                "view_points": [
                    {
                        "agent_state": {"position": to_habitat_position(p[0], p[1]), "rotation": [0.0, 0.0, 0.0, 1.0]},
                        "iou": 1.0,
                    }
                    for p in vps
                ],
                "scene_id": scene_id,
            }
        )
    return entries


def save_episodes(
    path: str | os.PathLike,
    episodes: list[ObjectNavEpisode],
    goals_by_category: dict[str, list[dict]],
    meta: dict | None = None,
) -> Path:
    """Writes a Habitat-style ``.json.gz`` atomically."""
    if not str(path).endswith(".json.gz"):
        raise EpisodeFileError(f"episode file '{path}' must end in .json.gz")
    return atomic_write_json(path, episodes_to_json(episodes, goals_by_category, meta), indent=None)


@dataclass
class EpisodeFile:
    episodes: list[ObjectNavEpisode]
    goals_by_category: dict[str, list[dict]]
    meta: dict


def read_episode_json(path: str | os.PathLike):
    """The decoded JSON of a ``.json.gz`` episode file."""
    p = Path(path)
    if not p.is_file():
        raise EpisodeFileError(f"episode file '{p}' does not exist")
    try:
        return json.loads(gzip.decompress(p.read_bytes()).decode("utf-8"))
    except (OSError, EOFError, gzip.BadGzipFile, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise EpisodeFileError(f"episode file '{p}' is not valid gzipped JSON ({type(exc).__name__}: {exc})") from None


def load_episodes(path: str | os.PathLike) -> EpisodeFile:
    """Reads a file written by :func:`save_episodes` (or a Habitat ObjectNav file with our blocks)."""
    return episodes_from_json(read_episode_json(path), Path(path))


def episodes_from_json(data, p: str | os.PathLike) -> EpisodeFile:
    """The episodes of a decoded episode file (``p`` names it in errors)."""
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise EpisodeFileError(f"episode file '{p}' has no 'episodes' list (not an ObjectNav dataset)")
    eps = []
    for i, e in enumerate(data["episodes"]):
        try:
            extra = e.get("aqf", {})
            x, y = from_habitat_position(e["start_position"])
            yaw = float(extra.get("start_yaw", habitat_quat_to_yaw(e["start_rotation"])))
            info = e.get("info", {})
            eps.append(
                ObjectNavEpisode(
                    episode_id=str(e["episode_id"]),
                    scene_id=str(e["scene_id"]),
                    scenario=str(extra.get("scenario", "objectnav")),
                    domain=str(extra.get("domain", "train")),
                    scene_seed=int(extra.get("scene_seed", -1)),
                    start=(x, y, yaw),
                    object_category=str(e["object_category"]),
                    geodesic_distance=float(info.get("geodesic_distance", float("nan"))),
                    euclidean_distance=float(info.get("euclidean_distance", float("nan"))),
                    closest_goal_object_id=int(info.get("closest_goal_object_id", -1)),
                    scene_edit=dict(extra.get("scene_edit", {})),
                )
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise EpisodeFileError(f"episode {i} in '{p}' is malformed: missing or bad field {exc}") from None
    return EpisodeFile(eps, dict(data.get("goals_by_category", {})), dict(data.get("aqf", {})))


def episode_dict(ep: ObjectNavEpisode) -> dict:
    return asdict(ep)
