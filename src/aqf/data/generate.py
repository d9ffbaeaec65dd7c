"""Dataset generation: episodes -> expert and recovery sample states -> labels -> frames -> shards.

Every shard is a pure function of (its episodes, the config, the seed): episode e's random streams
are seeded by (seed, split, e) and sample k's by (seed, split, e, k), so the rows do not depend on
how many workers run or on whether a run was interrupted and resumed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from aqf.data import store
from aqf.data.configuration_data import DataConfig
from aqf.data.episode_stream import EpisodeStream, merge_episode_files, save_shard_episodes, shard_episode_file
from aqf.data.integrity import file_checksums, writer_lock
from aqf.data.labeler import LabelInput, make_labeler
from aqf.data.landmarks import visible_objects
from aqf.data.provenance import labeling_identity
from aqf.data.samples import episode_states
from aqf.data.tasks import task_text
from aqf.errors import ConfigError, UnreachableGoalError, check_choice
from aqf.io import ensure_writable_dir
from aqf.sim.configuration_sim import SimConfig
from aqf.sim.episodes import ObjectNavEpisode
from aqf.sim.scenarios import scene_for_episode
from aqf.sim.world import World

if TYPE_CHECKING:  # the whole config is only a type hint here
    from aqf.config import AQFConfig

# split -> (visual domain, generator-seed offset). Offsets keep the layout seeds of train and val
# disjoint (see aqf.sim.scenarios.scene_seeds); shifted differs from both by domain.
SPLITS: dict[str, tuple[str, int]] = {"train": ("train", 0), "val": ("train", 1000), "shifted": ("shifted", 0)}
_SPLIT_SALT = {"train": 11, "val": 12, "shifted": 13}
# generation streams, so memory does not limit a split; the bound keeps the episode mix's counts
# exact in float64 and names a split far beyond what a machine renders (~4 episodes/s per core)
MAX_SPLIT_EPISODES = 10**7


def check_split(name: str) -> str:
    return check_choice("split", name, tuple(SPLITS))


@dataclass
class ShardReport:
    index: int
    rows: int
    candidates: int
    skipped_episodes: dict[str, int] = field(default_factory=dict)


@dataclass
class GenerateResult:
    root: Path
    rows: int
    shards_written: int
    shards_skipped: int
    seconds: float
    already_complete: bool = False


def split_identity(split: str, n_episodes: int, sim: SimConfig, data: DataConfig, seed: int) -> dict:
    """What makes two generations the same dataset."""
    return {
        "split": split,
        "domain": SPLITS[split][0],
        "episodes": int(n_episodes),
        "seed": int(seed),
        "labeling": labeling_identity(data),
        "horizon": data.sampling.horizon,
        "episodes_per_shard": data.dataset.episodes_per_shard,
        "config_digest": store.config_digest(
            {
                "sim": dataclasses.asdict(sim),
                "data": dataclasses.asdict(data)
                | {"dataset": {k: v for k, v in dataclasses.asdict(data.dataset).items() if k != "workers"}},
            }
        ),
    }


def encode_image(rgb: np.ndarray, fmt: str, quality: int = 95) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    if fmt == "png":
        Image.fromarray(rgb).save(buf, format="PNG", compress_level=1)
    else:
        Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def cap_template_share(templates: list[str], max_share: float, rng: np.random.Generator) -> list[int]:
    """Indices to keep so that no template exceeds ``max_share`` of the kept rows; only the
    over-represented templates lose rows (uniformly at random), order is preserved."""
    keep = np.ones(len(templates), bool)
    names = np.asarray(templates, dtype=object)
    for _ in range(len(set(templates))):
        counts = {t: int(((names == t) & keep).sum()) for t in set(templates)}
        n = int(keep.sum())
        worst = max(counts, key=lambda t: (counts[t], t)) if counts else None
        if worst is None or counts[worst] <= max_share * n:
            break
        others = n - counts[worst]
        allowed = max(1, int(np.floor(max_share * others / (1.0 - max_share)))) if max_share < 1 else counts[worst]
        idx = np.flatnonzero((names == worst) & keep)
        drop = rng.choice(idx, size=len(idx) - allowed, replace=False)
        keep[drop] = False
    return np.flatnonzero(keep).tolist()


def _episode_number(ep: ObjectNavEpisode) -> int:
    return int(ep.episode_id.rsplit("-", 1)[1])


def shard_rows(
    episodes: list[ObjectNavEpisode],
    sim: SimConfig,
    dc: DataConfig,
    split: str,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, list], ShardReport]:
    """Rows of one shard (column -> values), in episode order then sample order; ``sim`` and ``dc``
    are the simulator and data settings."""
    labeler = make_labeler(dc.labeler, dc.motion)
    salt = _SPLIT_SALT[split]
    min_px = max(1, int(dc.labeler.min_pixel_frac * sim.camera.width * sim.camera.height))
    worlds: dict[str, World] = {}
    cands = []
    skipped: dict[str, int] = {}
    for ep in episodes:
        e = _episode_number(ep)
        world = worlds.get(ep.scene_id)
        if world is None:
            world = worlds[ep.scene_id] = World(scene_for_episode(ep, sim), sim)
        rng = np.random.default_rng([seed, salt, e])
        try:
            states, roll = episode_states(world, ep, sim, dc.sampling, rng)
        except UnreachableGoalError:
            skipped["goal unreachable"] = skipped.get("goal unreachable", 0) + 1
            if progress:
                progress(1, 0)
            continue
        if not roll.success:
            skipped["expert failed"] = skipped.get("expert failed", 0) + 1
            if progress:
                progress(1, 0)
            continue
        task = task_text(ep.object_category, np.random.default_rng([seed, salt, e, 1]))
        renderer = world.renderer(seed=seed)
        for k, s in enumerate(states):
            srng = np.random.default_rng([seed, salt, e, 2, k])
            ds_ = dc.labeler.segmentation_downscale
            seg = renderer.segmentation(s.pose.x, s.pose.y, s.pose.yaw, ds_)
            vis = visible_objects(seg, world.scene, s.pose, min_px, ds_)
            lab = labeler.label(
                LabelInput(
                    s.chunk,
                    s.pose,
                    ep.object_category,
                    task,
                    vis,
                    world.scene,
                    sim.robot.radius,
                    at_goal=world.is_success(ep.object_category, s.pose.xy),
                ),
                srng,
            )
            cands.append((ep, e, k, s, vis, lab, task))
        if progress:
            progress(1, len(states))
    keep = cap_template_share(
        [c[5].instruction.template for c in cands],
        dc.dataset.max_template_share,
        np.random.default_rng([seed, salt, 3, _episode_number(episodes[0]) if episodes else 0]),
    )
    rows: dict[str, list] = {k: [] for k in store.features(dc.sampling.horizon)}
    for i in keep:
        ep, e, k, s, vis, lab, task = cands[i]
        world = worlds[ep.scene_id]
        rgb = world.renderer().rgb(s.pose.x, s.pose.y, s.pose.yaw, rng=np.random.default_rng([seed, salt, e, 4, k]))
        values = {
            "image": {"bytes": encode_image(rgb, dc.dataset.image_format, dc.dataset.jpeg_quality), "path": None},
            "task": task,
            "instruction": lab.text,
            "template": lab.instruction.template,
            "family": lab.instruction.family,
            "direction": lab.direction or "unresolved",
            "motion": lab.motion.template,
            "label_source": lab.source,
            "actions": s.chunk.actions.astype(np.float32),
            "mask": s.chunk.mask.astype(bool).tolist(),
            "progress": s.chunk.progress.astype(np.float32).tolist(),
            "progress_now": float(s.chunk.progress_now),
            "episode_id": ep.episode_id,
            "scene_id": ep.scene_id,
            "split": split,
            "domain": ep.domain,
            "scenario": ep.scenario,
            "object_category": ep.object_category,
            "sample_kind": s.kind,
            "step": int(s.step),
            "time_s": float(s.time_s),
            "pose": [s.pose.x, s.pose.y, s.pose.yaw],
            "visible_objects": [v.as_dict() for v in vis],
        }
        for key, v in values.items():
            rows[key].append(v)
    for w in worlds.values():
        w.close()
    return rows, ShardReport(-1, len(keep), len(cands), skipped)


# ----------------------------------------------------------------------------- workers
_QUEUE = None


def _init_worker(queue) -> None:
    global _QUEUE
    _QUEUE = queue
    # software GL (llvmpipe) would start one render thread per core in every worker; with one
    # worker per core that oversubscribes the CPU
    os.environ.setdefault("LP_NUM_THREADS", "1")


def _warm_up() -> None:
    """Imports what a shard needs and starts GL, so workers are ready when their first shard comes."""
    from aqf.sim.gl import require_gl

    store.features()
    require_gl()


def _queue_progress(n_ep: int, n_samples: int) -> None:
    if _QUEUE is not None:
        _QUEUE.put((n_ep, n_samples))


def _build_shard(
    root: str,
    index: int,
    episodes: list[ObjectNavEpisode],
    sim: SimConfig,
    data: DataConfig,
    split: str,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
) -> ShardReport:
    """Builds and writes shard ``index`` (in a worker process, progress goes through the queue)."""
    rows, rep = shard_rows(episodes, sim, data, split, seed, progress or _queue_progress)
    rep.index = index
    store.write_shard(
        Path(root),
        index,
        rows,
        data.sampling.horizon,
        {
            "episodes": [e.episode_id for e in episodes],
            "candidates": rep.candidates,
            "skipped_episodes": rep.skipped_episodes,
        },
    )
    return rep


def generate_split(
    split: str,
    n_episodes: int,
    out: str | Path,
    cfg: AQFConfig,
    workers: int | None = None,
    seed: int | None = None,
    show_progress: bool = True,
) -> GenerateResult:
    """Generates (or resumes) the dataset of ``split`` with ``n_episodes`` episodes into ``out``."""
    check_split(split)
    if not 1 <= n_episodes <= MAX_SPLIT_EPISODES:
        raise ConfigError(f"number of episodes must be in 1..{MAX_SPLIT_EPISODES}, got {n_episodes}")
    workers = cfg.data.dataset.workers if workers is None else int(workers)
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    seed = cfg.seed if seed is None else int(seed)
    root = Path(out)
    identity = split_identity(split, n_episodes, cfg.sim, cfg.data, seed)
    manifest = store.prepare_output(root, identity)
    t0 = time.time()
    if manifest is not None and manifest.get("state") == "complete":
        store.load_dataset_dir(root, cfg.data.sampling.horizon)  # validates what is there
        return GenerateResult(root, int(manifest.get("rows", 0)), 0, 0, 0.0, already_complete=True)
    ensure_writable_dir(root)  # a path that cannot be made is one error line, before any work
    with contextlib.ExitStack() as stack:
        stack.enter_context(writer_lock(root))  # a second `data generate` into this folder is refused at once
        pool = queue = None
        if workers > 1:
            # started first, so that the workers' imports and GL start overlap episode generation here
            ctx = mp.get_context("spawn")  # GL contexts and forked processes do not mix
            queue = ctx.Queue()
            pool = stack.enter_context(
                ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(queue,))
            )
            for _ in range(workers):
                pool.submit(_warm_up)
        domain, offset = SPLITS[split]
        per = cfg.data.dataset.episodes_per_shard
        n_shards = -(-n_episodes // per)
        stream = EpisodeStream(cfg.data.episodes, domain, n_episodes, seed + offset, cfg.sim, per)
        store.write_manifest(root, identity, state="generating", n_shards=n_shards)
        store.clean_partial_shards(root)
        written, skipped = _run_shards(
            root, stream, cfg.sim, cfg.data, split, seed, pool, queue, workers, show_progress
        )
        gen_stats = vars(stream.stats)
        merge_episode_files(root, n_shards, stream.file_meta())
    rows = finalize_dataset(root, n_shards, identity, cfg.data.sampling.horizon, {"episode_generation": gen_stats})
    return GenerateResult(root, rows, written, skipped, time.time() - t0)


def finalize_dataset(root: Path, n_shards: int, identity: dict, horizon: int, stats: dict) -> int:
    """Assembles the finished shards, writes the card and the manifest marked complete, then removes
    the shards. Returns the row count."""
    from aqf.data.card import write_card

    table = store.assemble(root, n_shards, horizon)
    skipped: dict[str, int] = {}
    candidates = 0
    for i in range(n_shards):
        meta = store.shard_meta(root, i)
        candidates += int(meta.get("candidates", 0))
        for k, v in meta.get("skipped_episodes", {}).items():
            skipped[k] = skipped.get(k, 0) + v
    stats = dict(stats, skipped_episodes=skipped, candidates=candidates)
    write_card(root, table, identity, stats)
    store.write_manifest(
        root, identity, state="complete", n_shards=n_shards, rows=len(table), **stats, checksums=file_checksums(root)
    )
    store.remove_shards(root)
    return len(table)


def _run_shards(
    root: Path,
    stream: EpisodeStream,
    sim: SimConfig,
    data: DataConfig,
    split: str,
    seed: int,
    pool,
    queue,
    workers: int,
    show_progress: bool,
) -> tuple[int, int]:
    """Builds every unfinished shard of ``stream``, in ``pool`` (progress through ``queue``) or here
    when it is None; at most ``workers + 1`` shards wait in the pool, so the next shard's episodes
    are drawn while the workers render and memory does not grow with the split. Returns (shards
    written, shards that were already finished)."""
    from concurrent.futures import FIRST_COMPLETED, wait

    from tqdm import tqdm

    horizon = data.sampling.horizon
    bar = tqdm(total=stream.n, unit="ep", desc=f"{split} samples", disable=not show_progress, dynamic_ncols=True)
    samples = 0
    start = time.time()

    def tick(n_ep: int, n_s: int) -> None:
        nonlocal samples
        samples += n_s
        bar.update(n_ep)
        bar.set_postfix(samples=samples, per_s=f"{samples / max(time.time() - start, 1e-9):.1f}")

    def drain() -> None:
        while queue is not None and not queue.empty():
            tick(*queue.get())

    def settle(pending: set, keep: int) -> set:
        while len(pending) > keep:
            done, pending = wait(pending, timeout=0.05, return_when=FIRST_COMPLETED)
            drain()
            for f in done:
                f.result()  # re-raises a worker's error here
        return pending

    written = skipped = 0
    pending: set = set()
    try:
        for index, (episodes, goals) in enumerate(stream):
            if store.finished_shard(root, index, horizon) is not None:
                _check_replayed(root, index, episodes)
                if not shard_episode_file(root, index).exists():
                    save_shard_episodes(root, index, episodes, goals)
                skipped += 1
                tick(len(episodes), 0)
                continue
            save_shard_episodes(root, index, episodes, goals)
            written += 1
            if pool is None:
                _build_shard(str(root), index, episodes, sim, data, split, seed, tick)
                continue
            pending.add(pool.submit(_build_shard, str(root), index, episodes, sim, data, split, seed))
            pending = settle(pending, workers)
            drain()
        settle(pending, 0)
        drain()
    finally:
        bar.close()
    return written, skipped


def _check_replayed(root: Path, index: int, episodes: list[ObjectNavEpisode]) -> None:
    """A finished shard must have been made from the episodes the replayed stream gives it."""
    recorded = store.shard_meta(root, index).get("episodes")
    replayed = [e.episode_id for e in episodes]
    if recorded is not None and list(recorded) != replayed:
        raise store.DatasetFileError(
            f"shard '{store.shard_dir(root, index)}' was made from other episodes than this generation gives it "
            f"({len(recorded)} recorded, first '{recorded[0] if recorded else None}'; replayed first "
            f"'{replayed[0]}'); delete it to regenerate that shard"
        )
