"""Import of recorded Habitat ObjectNav trajectories (e.g. HM3D) into the sample dataset format.

Layouts of the source directory (both may be combined)::

    SRC/episodes.json.gz                      one Habitat ObjectNav episode file (ObjectNavDatasetV1), or
    SRC/<split>.json.gz + SRC/content/<scene>.json.gz   HM3D's layout: an (often empty) top-level file
                                              and one file per scene (episode ids restart in each)
    SRC/trajectories/<scene>/<episode_id>/    a recording, keyed by scene (``<scene>`` = the basename of
                                              the episode's ``scene_id`` up to its first dot) and id
    SRC/trajectories/<episode_id>/            the older flat key (only when ids are unique)

A recording holds ``rgb/*.png`` (or .jpg), one frame per recorded step in name order, and the
agent states either in ``poses.json``::

    {"position": [[x, y, z], ...],       agent_state.position per step (Habitat frame, y up)
     "rotation": [[x, y, z, w], ...],    agent_state.rotation per step (quaternion, Habitat order)
     "time_s": [...],                    optional: seconds of each step (default: step * --step-dt)
     "geodesic_distance": [...]}         optional: distance to goal per step (progress-to-go)

or, without ``poses.json``, in the episode's ``reference_replay`` (Habitat-Web / PIRLNav
demonstrations: a list of ``{"action": ..., "agent_state": {"position": [...], "rotation": [...]}}``,
one per step). ``aqf sim record`` writes this layout from our simulator.

Rows of a scene-keyed recording get the episode id ``<scene>:<episode_id>``, so ids that Habitat's
loader renumbers per file do not collide. Poses are converted to our z-up frame (``aqf.sim.episodes``:
x = x, y = -z, yaw = heading + pi/2). Every ``sample_every_s`` of recorded time becomes one sample: its
frame, and the chunk of poses at t + k * waypoint_dt interpolated from the recording (steps past the
recording's end are padding). Without geodesic distances, progress-to-go is the remaining recorded
path length over the total. Instructions come from the rule labeler's motion rules only (no
segmentation is recorded, so no landmark can be named); the card states the label source. Episodes
without a trajectory folder are skipped and counted.
"""

from __future__ import annotations

import io
import json
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from aqf.data import store
from aqf.data.chunks import chunk_at_time
from aqf.data.configuration_data import SamplingConfig
from aqf.data.generate import finalize_dataset
from aqf.data.integrity import writer_lock
from aqf.data.labeler import LabelInput, RuleLabeler
from aqf.data.tasks import task_text
from aqf.errors import AQFError
from aqf.sim.episodes import (
    ObjectNavEpisode,
    episodes_from_json,
    from_habitat_position,
    habitat_quat_to_yaw,
    read_episode_json,
)
from aqf.sim.robot import Pose

if TYPE_CHECKING:  # the whole config is only a type hint here
    from aqf.config import AQFConfig

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _fail(path: Path, what: str) -> store.DatasetFileError:
    return store.DatasetFileError(f"'{path}': {what}")


def poses_from_states(pos, rot, where: str) -> np.ndarray:
    """(T, 3) poses in our frame from Habitat agent-state positions (T, 3) and rotations (T, 4);
    errors name ``where``."""
    try:
        pos = np.asarray(pos, dtype=np.float64)
        rot = np.asarray(rot, dtype=np.float64)
    except (TypeError, ValueError):
        raise store.DatasetFileError(f"{where}: positions and rotations must be lists of numbers") from None
    if pos.ndim != 2 or pos.shape[1] != 3 or rot.ndim != 2 or rot.shape[1] != 4 or len(pos) != len(rot):
        raise store.DatasetFileError(
            f"{where}: 'position' must be (T, 3) and 'rotation' (T, 4), got {pos.shape} and {rot.shape}"
        )
    if len(pos) == 0:
        raise store.DatasetFileError(f"{where}: holds no poses")
    for name, arr in (("position", pos), ("rotation", rot)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
        if len(bad):
            raise store.DatasetFileError(f"{where}: '{name}' has NaN or inf at step {int(bad[0])}")
    norms = np.linalg.norm(rot, axis=1)
    if np.any(norms < 1e-6):
        raise store.DatasetFileError(
            f"{where}: 'rotation' has a zero quaternion at step {int(np.flatnonzero(norms < 1e-6)[0])}"
        )
    return np.array([[*from_habitat_position(p), habitat_quat_to_yaw(q / n)] for p, q, n in zip(pos, rot, norms)])


def read_trajectory(
    folder: Path, replay: tuple[list, list, str] | None = None
) -> tuple[list[Path], np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Frames, (T, 3) poses in our frame, optional times and geodesic distances of one recording.
    ``replay``: (positions, rotations, where) of the episode's ``reference_replay``, used when the
    folder has no ``poses.json``."""
    pfile = folder / "poses.json"
    if not pfile.exists() and replay is not None:
        poses, extras = poses_from_states(replay[0], replay[1], replay[2]), [None, None]
    else:
        try:
            data = json.loads(pfile.read_text())
        except FileNotFoundError:
            raise _fail(pfile, "missing (a trajectory needs poses.json or a reference_replay in its episode)") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise _fail(pfile, f"not valid JSON ({exc})") from None
        if not isinstance(data, dict) or "position" not in data or "rotation" not in data:
            raise _fail(pfile, "needs 'position' and 'rotation' lists")
        poses = poses_from_states(data["position"], data["rotation"], f"'{pfile}'")
        extras = []
        for key in ("time_s", "geodesic_distance"):
            v = data.get(key)
            if v is None:
                extras.append(None)
                continue
            arr = np.asarray(v, dtype=np.float64)
            if arr.shape != (len(poses),) or not np.isfinite(arr).all():
                raise _fail(pfile, f"'{key}' must hold {len(poses)} finite numbers")
            extras.append(arr)
        if extras[0] is not None and np.any(np.diff(extras[0]) <= 0):
            raise _fail(pfile, "'time_s' must be strictly increasing")
    frames = sorted(p for p in (folder / "rgb").glob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(frames) != len(poses):
        raise _fail(folder / "rgb", f"holds {len(frames)} frames for {len(poses)} poses")
    return frames, poses, extras[0], extras[1]


@dataclass
class SourceEpisode:
    """One episode of the source with where its recording lies. ``key``: the rows' episode id."""

    episode: ObjectNavEpisode
    key: str
    folder: Path
    replay: tuple[list, list, str] | None


def scene_key(scene_id: str) -> str:
    """The scene's folder name under ``trajectories/``: the basename of ``scene_id`` up to its first
    dot (``hm3d/train/00006-HkseAnWCgqk/HkseAnWCgqk.basis.glb`` -> ``HkseAnWCgqk``)."""
    name = os.path.basename(str(scene_id))
    return name.split(".")[0] or name


def episode_files(src: Path) -> list[Path]:
    """The top-level ``*.json.gz`` files of ``src`` and those under ``src/content/``."""
    content = src / "content"
    files = sorted(src.glob("*.json.gz")) + (sorted(content.glob("*.json.gz")) if content.is_dir() else [])
    if not files:
        raise AQFError(
            f"no episode file in '{src}': expected episodes.json.gz, or <split>.json.gz with content/<scene>.json.gz"
        )
    return files


def _replay(raw: dict, where: str) -> tuple[list, list, str] | None:
    steps = raw.get("reference_replay")
    if steps is None:
        return None
    if not isinstance(steps, list) or not steps:
        raise store.DatasetFileError(f"{where}: 'reference_replay' must be a non-empty list of steps")
    pos, rot = [], []
    for j, step in enumerate(steps):
        st = step.get("agent_state") if isinstance(step, dict) else None
        if not isinstance(st, dict) or "position" not in st or "rotation" not in st:
            raise store.DatasetFileError(f"{where}: reference_replay step {j} has no agent_state position and rotation")
        pos.append(st["position"])
        rot.append(st["rotation"])
    return pos, rot, where


def discover_episodes(src: Path) -> tuple[list[SourceEpisode], int]:
    """(episodes with a recording, number of source episodes) of ``src`` (layouts in the module docstring)."""
    tdir = src / "trajectories"
    found: list[tuple[ObjectNavEpisode, dict, Path]] = []
    for f in episode_files(src):
        data = read_episode_json(f)
        for raw, ep in zip(data["episodes"], episodes_from_json(data, f).episodes):
            found.append((ep, raw, f))
    ids = Counter(ep.episode_id for ep, _, _ in found)
    pairs = Counter((scene_key(ep.scene_id), ep.episode_id) for ep, _, _ in found)
    out = []
    for ep, raw, f in found:
        sk = scene_key(ep.scene_id)
        if pairs[(sk, ep.episode_id)] > 1:
            raise AQFError(
                f"'{f}': episode '{ep.episode_id}' of scene '{sk}' appears {pairs[(sk, ep.episode_id)]} times"
            )
        where = f"'{f}': episode '{ep.episode_id}' (scene '{sk}')"
        nested, flat = tdir / sk / ep.episode_id, tdir / ep.episode_id
        if nested.is_dir():
            out.append(SourceEpisode(ep, f"{sk}:{ep.episode_id}", nested, _replay(raw, where)))
        elif flat.is_dir():
            if ids[ep.episode_id] > 1:
                scenes = sorted({scene_key(e.scene_id) for e, _, _ in found if e.episode_id == ep.episode_id})
                raise AQFError(
                    f"episode id '{ep.episode_id}' belongs to {ids[ep.episode_id]} episodes (scenes {scenes}), so "
                    f"'{flat}' is ambiguous: key recordings by scene, trajectories/<scene>/<episode_id>"
                )
            out.append(SourceEpisode(ep, ep.episode_id, flat, _replay(raw, where)))
    return out, len(found)


def _frame_bytes(path: Path) -> bytes:
    from PIL import Image, UnidentifiedImageError

    raw = path.read_bytes()
    try:
        with Image.open(io.BytesIO(raw)) as im:
            im.verify()
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise _fail(path, f"not a readable image ({exc})") from None
    return raw


def import_identity(src: Path, split: str, cfg: AQFConfig, step_dt: float, listing: list[str]) -> dict:
    return {
        "source": str(src.resolve()),
        "split": split,
        "domain": "habitat",
        "step_dt": float(step_dt),
        "horizon": cfg.data.sampling.horizon,
        "episodes_per_shard": cfg.data.dataset.episodes_per_shard,
        "sample_every_s": cfg.data.sampling.sample_every_s,
        "waypoint_dt": cfg.sim.controller.waypoint_dt,
        "seed": int(cfg.seed),
        "listing_digest": store.config_digest(listing),
    }


def import_habitat(
    src: str | Path,
    out: str | Path,
    cfg: AQFConfig,
    split: str = "train",
    step_dt: float = 0.5,
    show_progress: bool = True,
) -> tuple[int, dict]:
    """Converts ``src`` (layout in the module docstring) into a dataset at ``out``; returns (rows, stats)."""
    from tqdm import tqdm

    src, root = Path(src), Path(out)
    if not src.is_dir():
        raise AQFError(f"Habitat source '{src}' is not a directory")
    if step_dt <= 0:
        raise AQFError(f"--step-dt must be > 0, got {step_dt}")
    present, n_source = discover_episodes(src)
    if not present:
        raise AQFError(
            f"no episode of '{src}' has a recording under '{src / 'trajectories'}' "
            "(<scene>/<episode_id>/ or <episode_id>/)"
        )
    identity = import_identity(src, split, cfg, step_dt, [e.key for e in present])
    manifest = store.prepare_output(root, identity)
    if manifest is not None and manifest.get("state") == "complete":
        table, _ = store.load_dataset_dir(root, cfg.data.sampling.horizon)
        return len(table), {"already_complete": True}
    root.mkdir(parents=True, exist_ok=True)
    with writer_lock(root):  # one writer per output folder
        per = cfg.data.dataset.episodes_per_shard
        shards = [present[i : i + per] for i in range(0, len(present), per)]
        store.write_manifest(root, identity, state="generating", n_shards=len(shards))
        store.clean_partial_shards(root)
        H = cfg.data.sampling.horizon
        dt = cfg.sim.controller.waypoint_dt
        labeler = RuleLabeler(cfg.data.labeler, cfg.data.motion)
        t0 = time.time()
        with tqdm(total=len(present), unit="ep", desc="import", disable=not show_progress) as bar:
            for si, eps in enumerate(shards):
                if store.finished_shard(root, si, H) is not None:
                    bar.update(len(eps))
                    continue
                rows: dict[str, list] = {k: [] for k in store.features(H)}
                for se in eps:
                    _import_episode(se, rows, labeler, cfg.data.sampling, cfg.seed, split, step_dt, dt)
                    bar.update(1)
                store.write_shard(
                    root, si, rows, H, {"episodes": [e.key for e in eps], "candidates": len(rows["task"])}
                )
        stats = {
            "source_episodes": n_source,
            "episodes_without_trajectory": n_source - len(present),
            "seconds": round(time.time() - t0, 2),
        }
        n = finalize_dataset(root, len(shards), identity, H, stats)
        return n, stats


def _import_episode(
    se: SourceEpisode,
    rows: dict,
    labeler: RuleLabeler,
    sampling: SamplingConfig,
    seed: int,
    split: str,
    step_dt: float,
    dt: float,
) -> None:
    """Appends the rows of one episode (``sampling``: how often and how far ahead; ``dt``: the
    waypoint spacing) to ``rows``."""
    ep = se.episode
    frames, poses, times, geo = read_trajectory(se.folder, se.replay)
    times = step_dt * np.arange(len(poses)) if times is None else times - times[0]
    if geo is None:
        seg = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
        geo = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
    norm = float(geo[0]) if geo[0] > 1e-6 else 1.0
    e = int(store.config_digest(se.key)[:8], 16)  # stable per-episode seed (hash() is salted)
    task = task_text(ep.object_category, np.random.default_rng([seed, e, 1]))
    every = sampling.sample_every_s
    picks, last = [], -np.inf
    for i, t in enumerate(times):
        if t - last >= every - 1e-9:
            picks.append(i)
            last = t
    if picks[-1] != len(times) - 1:
        picks.append(len(times) - 1)
    for k, i in enumerate(picks):
        chunk = chunk_at_time(times, poses, float(times[i]), dt, sampling.horizon, geo, norm)
        pose = Pose(*poses[i])
        lab = labeler.label(LabelInput(chunk, pose, ep.object_category, task), np.random.default_rng([seed, e, 2, k]))
        values = {
            "image": {"bytes": _frame_bytes(frames[i]), "path": None},
            "task": task,
            "instruction": lab.text,
            "template": lab.instruction.template,
            "family": lab.instruction.family,
            "direction": lab.direction,
            "motion": lab.motion.template,
            "label_source": "rule-motion-only",
            "actions": chunk.actions,
            "mask": chunk.mask.tolist(),
            "progress": chunk.progress.tolist(),
            "progress_now": chunk.progress_now,
            "episode_id": se.key,
            "scene_id": ep.scene_id,
            "split": split,
            "domain": "habitat",
            "scenario": ep.scenario,
            "object_category": ep.object_category,
            "sample_kind": "expert",
            "step": int(i),
            "time_s": float(times[i]),
            "pose": pose.as_array().tolist(),
            "visible_objects": [],
        }
        for key, v in values.items():
            rows[key].append(v)
