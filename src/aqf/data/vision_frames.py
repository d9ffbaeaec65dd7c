"""Frames with dense object labels for the vision tower's pretraining (``aqf train vision``).

A real Qwen2.5-VL inherits a vision encoder pretrained on billions of images; the in-project tiny
backbone's tower starts from random weights and sees only a few thousand navigation frames. This
module renders cheap extra frames - random free poses in freshly generated apartments, no expert,
no labels from language - together with each frame's object-category map from the simulator's
segmentation, so the tower can first learn *what is where* in the image (dense targets per
visual token, :func:`token_coverage`).

Scenes come from their own layout-seed stream (:func:`vision_scene_index`), disjoint from the
episode generators' streams, so no frame shows a scene of a ``val`` or ``shifted`` data split.
``stream`` 0 is for training, 1 for the held-out frames the tower is scored on.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from aqf.errors import AQFError, ConfigError
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.objects import CATEGORIES

BACKGROUND = -1  # walls, floor, ceiling
# Episode generators use layout indices (seed * 16 + salt) * 100_000 + k (aqf.sim.scenarios), far
# below this base for any seed a split can have.
VISION_SCENE_BASE = 10**15
STREAM_STRIDE = 10**12


@dataclass
class VisionFrames:
    """``images``: (N, H, W, 3) uint8 frames; ``categories``: (N, H // d, W // d) int8 index into
    :data:`aqf.sim.objects.CATEGORIES` per pixel of the segmentation rendered at downscale d
    (``BACKGROUND`` = -1); ``scene_seeds``: (N,) layout seed of each frame's apartment."""

    images: np.ndarray
    categories: np.ndarray
    scene_seeds: np.ndarray
    domain: str
    skipped_scenes: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.images)


def vision_scene_index(stream: int, seed: int, k: int) -> int:
    """The layout index of the k-th vision-pretraining scene of ``stream`` for ``seed``."""
    if stream < 0 or seed < 0 or k < 0:
        raise ConfigError(f"stream, seed and k must be >= 0, got {stream}, {seed}, {k}")
    return VISION_SCENE_BASE + stream * STREAM_STRIDE + seed * 100_000 + k


def render_vision_frames(
    sim: SimConfig,
    domain: str,
    scenes: int,
    views_per_scene: int,
    seed: int,
    stream: int = 0,
    downscale: int = 2,
    progress: Callable[[int], None] | None = None,
    workers: int = 1,
    pool=None,
) -> VisionFrames:
    """``scenes`` x ``views_per_scene`` frames from uniformly drawn free poses (random heading) of
    apartments of ``domain``; a pure function of its arguments except ``workers`` (processes that
    render scenes in parallel; the frames are the same for any count; ``pool``: an executor of
    such processes to use instead of starting one, see :func:`render_pool`). ``progress(n)`` is called
    with the number of frames after each scene (after each chunk of scenes with workers). A scene
    whose layout cannot be generated is skipped and counted in ``skipped_scenes`` (by reason); if
    every scene fails, an error names the reasons."""
    if scenes < 1 or views_per_scene < 1:
        raise ConfigError(f"scenes and views_per_scene must be >= 1, got {scenes}, {views_per_scene}")
    if downscale < 1:
        raise ConfigError(f"downscale must be >= 1, got {downscale}")
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    args = (sim, domain, views_per_scene, seed, stream, downscale)
    if pool is None and (workers == 1 or scenes < 2 * workers):
        parts = [_render_scenes(range(scenes), *args, progress=progress)]
    else:
        # chunks of a few scenes keep the progress bar moving; map() returns them in scene order
        chunks = [range(a, min(a + 4, scenes)) for a in range(0, scenes, 4)]
        parts = []
        with contextlib.nullcontext(pool) if pool is not None else render_pool(workers) as executor:
            for part in executor.map(_render_scenes, chunks, *([a] * len(chunks) for a in args)):
                parts.append(part)
                if progress is not None:
                    progress(sum(len(p[0]) for p in parts))
    images = [im for p in parts for im in p[0]]
    skipped: dict[str, int] = {}
    for p in parts:
        for reason, n in p[3].items():
            skipped[reason] = skipped.get(reason, 0) + n
    if not images:
        raise AQFError(f"no vision-pretraining scene of domain '{domain}' could be generated: {skipped}")
    return VisionFrames(
        np.stack(images),
        np.stack([c for p in parts for c in p[1]]),
        np.asarray([s for p in parts for s in p[2]], dtype=np.int64),
        domain,
        skipped,
    )


def concat_frames(parts: list[VisionFrames]) -> VisionFrames:
    """The frames of ``parts`` in order, as one set (its ``domain``: the parts' joined by "+")."""
    if not parts:
        raise AQFError("concat_frames needs at least one set of frames")
    if len(parts) == 1:
        return parts[0]
    skipped: dict[str, int] = {}
    for p in parts:
        for reason, n in p.skipped_scenes.items():
            skipped[f"{p.domain}: {reason}"] = skipped.get(f"{p.domain}: {reason}", 0) + n
    return VisionFrames(
        np.concatenate([p.images for p in parts]),
        np.concatenate([p.categories for p in parts]),
        np.concatenate([p.scene_seeds for p in parts]),
        "+".join(p.domain for p in parts),
        skipped,
    )


def render_pool(workers: int):
    """An executor of ``workers`` processes for :func:`render_vision_frames` (a context manager).
    Spawned, not forked: GL contexts and forked processes do not mix (as in data generation)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))


def _render_scenes(
    ks,
    sim: SimConfig,
    domain: str,
    views_per_scene: int,
    seed: int,
    stream: int,
    downscale: int,
    progress: Callable[[int], None] | None = None,
) -> tuple[list, list, list, dict[str, int]]:
    """The frames of scenes ``ks`` (global scene numbers, so each scene's draws do not depend on how
    the scenes are split among workers): images, category maps, layout seeds, skipped by reason."""
    from aqf.sim.domains import layout_seed
    from aqf.sim.layout import generate_apartment
    from aqf.sim.world import World

    images, cats, seeds = [], [], []
    skipped: dict[str, int] = {}
    for k in ks:
        s = layout_seed(domain, vision_scene_index(stream, seed, k))
        try:
            scene = generate_apartment(s, domain, sim.scene, sim.robot.radius, sim.planner.clearance)
        except AQFError as exc:
            reason = str(exc).split(":")[0]
            skipped[reason] = skipped.get(reason, 0) + 1
            continue
        world = World(scene, sim)
        try:
            renderer = world.renderer(seed=s)
            rng = np.random.default_rng([int(seed), int(stream), k, 5150])
            free = np.nonzero(world.grid.free_metric)[0]
            # object index -> category index; the extra last entry maps BACKGROUND (-1) to -1
            lut = np.array([CATEGORIES.index(o.category) for o in scene.objects] + [BACKGROUND], dtype=np.int8)
            for _ in range(views_per_scene):
                x, y = (
                    world.grid.centers[free[int(rng.integers(len(free)))]] + rng.uniform(-0.5, 0.5, 2) * world.grid.cell
                )
                yaw = float(rng.uniform(-np.pi, np.pi))
                images.append(renderer.rgb(x, y, yaw, rng))
                cats.append(lut[renderer.segmentation(x, y, yaw, downscale)])
                seeds.append(s)
        finally:
            world.close()
        if progress is not None:
            progress(len(images))
    return images, cats, seeds, skipped


def token_coverage(categories: np.ndarray, grid_hw: tuple[int, int], n_categories: int = len(CATEGORIES)) -> np.ndarray:
    """Share of each visual token's image area covered by each category.

    Args:
        categories: (N, Hs, Ws) category index per pixel (``BACKGROUND`` = -1).
        grid_hw: the merged visual-token grid (rows, columns) the processor gives a frame.
    Returns:
        (N, rows * cols, n_categories) float32 in [0, 1]; each token's shares sum to <= 1.
    """
    n, hs, ws = categories.shape
    gh, gw = int(grid_hw[0]), int(grid_hw[1])
    if gh < 1 or gw < 1 or gh > hs or gw > ws:
        raise ConfigError(f"token grid {gh}x{gw} must lie within the category map {hs}x{ws}")
    row_bin = np.arange(hs) * gh // hs
    col_bin = np.arange(ws) * gw // ws
    area = np.bincount(row_bin, minlength=gh)[:, None] * np.bincount(col_bin, minlength=gw)[None, :]
    cell = row_bin[:, None] * gw + col_bin[None, :]  # (Hs, Ws) token index of each pixel
    out = np.zeros((n, gh * gw, n_categories), dtype=np.float32)
    valid = categories >= 0
    frame = np.broadcast_to(np.arange(n)[:, None, None], categories.shape)
    np.add.at(out, (frame[valid], np.broadcast_to(cell, categories.shape)[valid], categories[valid]), 1.0)
    return out / area.reshape(1, -1, 1).astype(np.float32)
