"""Expert rollouts rendered as GIF / MP4: first-person view beside the top-down map."""

from __future__ import annotations

import zlib
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from PIL import Image

from aqf.errors import AQFError
from aqf.io import atomic_path
from aqf.sim.episodes import ObjectNavEpisode
from aqf.sim.expert import ExpertRollout, run_expert
from aqf.sim.robot import Pose
from aqf.sim.topdown import draw_scene
from aqf.sim.world import World


def compose_frame(rgb: np.ndarray, world: World, pose, rollout: ExpertRollout, upto: int, category: str) -> np.ndarray:
    h = rgb.shape[0]
    goals = world.goals(category)
    cv = draw_scene(
        world.scene,
        scale=30.0,
        view_points=goals.view_points,
        path=rollout.path.points,
        trail=rollout.poses[: upto + 1],
        robot=tuple(pose),
        robot_radius=world.cfg.robot.radius,
        labels=False,
    )
    m = Image.fromarray(cv.array())
    m = m.resize((max(1, int(m.width * h / m.height)), h), Image.BILINEAR)
    return np.concatenate([rgb, np.asarray(m)], axis=1)


def render_rollout(
    world: World, episode: ObjectNavEpisode, out_path: str | Path, every: int = 4, fps: int = 8, max_frames: int = 400
) -> ExpertRollout:
    """Runs the expert on ``episode`` and writes the video (format from the suffix: .gif or .mp4)."""
    out_path = Path(out_path)
    if out_path.suffix not in (".gif", ".mp4"):
        raise AQFError(f"rollout output '{out_path}' must end in .gif or .mp4")
    rollout = run_expert(world, Pose(*episode.start), episode.object_category)
    renderer = world.renderer(seed=zlib.crc32(episode.episode_id.encode()))
    idx = list(range(0, len(rollout.poses), every))
    if idx[-1] != len(rollout.poses) - 1:
        idx.append(len(rollout.poses) - 1)
    idx = idx[:max_frames]
    frames = []
    for i in idx:
        x, y, yaw = rollout.poses[i]
        frames.append(compose_frame(renderer.rgb(x, y, yaw), world, (x, y, yaw), rollout, i, episode.object_category))
    # even sizes for video codecs
    hh, ww = frames[0].shape[:2]
    frames = [f[: hh - hh % 2, : ww - ww % 2] for f in frames]
    with atomic_path(out_path) as tmp:
        if out_path.suffix == ".gif":
            imageio.mimsave(tmp, frames, format="GIF", duration=1.0 / fps, loop=0)
        else:
            imageio.mimsave(tmp, frames, format="FFMPEG", fps=fps, codec="libx264", quality=7, macro_block_size=1)
    return rollout
