"""Evaluation figures: trajectory overlays (8 thin samples, the representative bold) on the
first-person frame and on the top-down map, rollout GIFs rebuilt from the per-step logs, and bar
charts with 95% intervals comparing models."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from aqf.io import atomic_path
from aqf.plotting import pyplot, save_figure
from aqf.sim.robot import Pose, local_to_world
from aqf.sim.topdown import draw_scene

SAMPLE_COLOR = (255, 200, 0, 150)
CHOSEN_COLOR = (230, 30, 30, 255)
MODEL_COLORS = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c"]


@dataclass(frozen=True)
class Pinhole:
    """The robot camera as rendered (``aqf.sim.mjcf``): square pixels, horizontal FOV ``hfov_deg``,
    mounted ``height_m`` above the floor, pitched by ``pitch_deg`` (negative looks down)."""

    width: int
    height: int
    hfov_deg: float
    height_m: float
    pitch_deg: float = 0.0

    @classmethod
    def of(cls, camera, visual=None) -> "Pinhole":
        dh = getattr(visual, "camera_height_offset", 0.0) if visual is not None else 0.0
        df = getattr(visual, "hfov_offset_deg", 0.0) if visual is not None else 0.0
        return cls(camera.width, camera.height, camera.hfov_deg + df, camera.height_m + dh, camera.pitch_deg)

    def project_floor(self, local_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (u, v) of floor points (K, 2) in the robot frame (x forward, y left) and a mask of
        the points in front of the camera."""
        p = np.asarray(local_xy, dtype=np.float64).reshape(-1, 2)
        th = np.deg2rad(self.pitch_deg)
        rel = np.stack([p[:, 0], p[:, 1], np.full(len(p), -self.height_m)], 1)
        fwd = np.array([np.cos(th), 0.0, np.sin(th)])
        up = np.array([-np.sin(th), 0.0, np.cos(th)])
        depth = rel @ fwd
        f = (self.width / 2) / np.tan(np.deg2rad(self.hfov_deg) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.width / 2 - f * p[:, 1] / depth
            v = self.height / 2 - f * (rel @ up) / depth
        return np.stack([u, v], 1), depth > 0.05


def _dense_local(traj: np.ndarray) -> np.ndarray:
    pts = np.vstack([[0.0, 0.0], np.asarray(traj, dtype=np.float64)[:, :2]])
    out = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        out.extend(a + (b - a) * t for t in np.linspace(0, 1, 6)[1:])
    return np.asarray(out)


def first_person_overlay(rgb: np.ndarray, samples: np.ndarray, chosen: int, cam: Pinhole, scale: int = 2) -> np.ndarray:
    """The frame (upscaled ``scale`` x) with every sample thin and the representative bold."""
    img = (
        Image.fromarray(np.asarray(rgb, dtype=np.uint8))
        .resize((rgb.shape[1] * scale, rgb.shape[0] * scale), Image.NEAREST)
        .convert("RGBA")
    )
    layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    order = [k for k in range(len(samples)) if k != chosen] + [chosen]
    for k in order:
        uv, ok = cam.project_floor(_dense_local(samples[k]))
        pts = [tuple(scale * q) for q, good in zip(uv, ok) if good]
        if len(pts) >= 2:
            draw.line(
                pts, fill=CHOSEN_COLOR if k == chosen else SAMPLE_COLOR, width=3 * scale if k == chosen else scale
            )
    return np.asarray(Image.alpha_composite(img, layer).convert("RGB"))


def topdown_overlay(
    scene,
    pose: Pose,
    samples: np.ndarray,
    chosen: int,
    trail: np.ndarray | None = None,
    robot_radius: float = 0.18,
    scale: float = 30.0,
    view_points: dict | None = None,
) -> np.ndarray:
    """The top-down map with the robot's trail, the samples (thin) and the representative (bold)."""
    cv = draw_scene(
        scene,
        scale=scale,
        view_points=view_points,
        trail=trail,
        robot=(pose.x, pose.y, pose.yaw),
        robot_radius=robot_radius,
        labels=True,
    )
    order = [k for k in range(len(samples)) if k != chosen] + [chosen]
    for k in order:
        w = np.vstack([pose.xy[None], local_to_world(pose, np.asarray(samples[k])[:, :2])])
        cv.line(w, CHOSEN_COLOR if k == chosen else SAMPLE_COLOR, 3 if k == chosen else 1)
    return cv.array()


def side_by_side(left: np.ndarray, right: np.ndarray, caption: str | None = None) -> np.ndarray:
    """Two images at the left one's height, with an optional caption strip below."""
    h = left.shape[0]
    r = Image.fromarray(right)
    r = r.resize((max(1, int(r.width * h / r.height)), h), Image.BILINEAR)
    out = np.concatenate([left, np.asarray(r)], axis=1)
    if caption:
        strip = Image.new("RGB", (out.shape[1], 22), (255, 255, 255))
        ImageDraw.Draw(strip).text((4, 4), caption[:160], fill=(0, 0, 0), font=_font())
        out = np.concatenate([out, np.asarray(strip)], axis=0)
    return out


def _font():
    """Pillow's scalable default font (>= 10.1), else its bitmap font."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=13)
    except TypeError:
        return ImageFont.load_default()


def save_gif(frames: list[np.ndarray], path: str | Path, fps: float = 2.0) -> Path:
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h = min(f.shape[0] for f in frames)
    w = min(f.shape[1] for f in frames)
    with atomic_path(path) as tmp:
        imageio.mimsave(tmp, [f[:h, :w] for f in frames], format="GIF", duration=1.0 / fps, loop=0)
    return path


def step_caption(step: dict) -> str:
    ood = " [OOD]" if step.get("ood") else ""
    return (
        f'step {step["step"]}: "{step.get("instruction", "")}"{ood} | oracle: "{step.get("oracle_instruction")}" | '
        f"traj {step.get('trajectory_direction')}"
    )


def episode_frames(world, episode: dict, steps: list[dict], cam: Pinhole, seed: int, frame_rng) -> list[np.ndarray]:
    """Rollout frames of one logged episode, rebuilt from its step records: the frame the policy saw
    (re-rendered with the logged seed stream ``frame_rng(step)``) with its samples, beside the map."""
    frames = []
    trail = np.asarray(episode.get("trail") or [], dtype=np.float64).reshape(-1, 3)
    renderer = world.renderer(seed=seed)
    for s in steps:
        if "samples" not in s:
            continue
        pose = Pose(*s["pose"])
        rgb = renderer.rgb(pose.x, pose.y, pose.yaw, rng=frame_rng(s["step"]))
        samples = np.asarray(s["samples"])
        fp = first_person_overlay(rgb, samples, s["chosen"], cam, scale=1)  # GIFs at the camera's size
        upto = trail[: int(s.get("trail_index", 0)) + 1] if len(trail) else None
        td = topdown_overlay(world.scene, pose, samples, s["chosen"], upto, world.cfg.robot.radius, scale=20.0)
        frames.append(side_by_side(fp, td, step_caption(s)))
    return frames


# --------------------------------------------------------------------------- bar charts
def bar_chart(
    groups: list[str],
    series: dict[str, list[dict | None]],
    title: str,
    ylabel: str,
    path: str | Path,
    percent: bool = True,
) -> Path:
    """Grouped bars with asymmetric 95% error bars. ``series``: model -> one metric dict per group
    (``value``, ``lo``, ``hi``; None for a missing cell)."""
    plt = pyplot()
    k = max(1, len(series))
    width = 0.8 / k
    fig, ax = plt.subplots(figsize=(max(5.0, 1.4 * len(groups) + 1.5), 3.4), dpi=120)
    x = np.arange(len(groups))
    mult = 100.0 if percent else 1.0
    for j, (name, vals) in enumerate(series.items()):
        v = np.array([np.nan if c is None else c["value"] for c in vals], dtype=float) * mult
        lo = np.array([np.nan if c is None else c["lo"] for c in vals], dtype=float) * mult
        hi = np.array([np.nan if c is None else c["hi"] for c in vals], dtype=float) * mult
        err = np.nan_to_num(np.stack([v - lo, hi - v]), nan=0.0).clip(min=0)
        ax.bar(
            x + (j - (k - 1) / 2) * width,
            np.nan_to_num(v),
            width,
            yerr=err,
            capsize=3,
            label=name,
            color=MODEL_COLORS[j % len(MODEL_COLORS)],
        )
    ax.set_xticks(x, groups, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if percent:
        ax.set_ylim(0, 105)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)
