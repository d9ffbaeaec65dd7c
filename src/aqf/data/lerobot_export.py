"""Export of a sample dataset as a LeRobotDataset v3.0 folder (``aqf data export-lerobot``), so a
LeRobot user opens our data with ``LeRobotDataset(repo_id, root=OUT)``.

Layout written (LeRobot's codebase version ``v3.0``; frames as ``image`` features, not video, which
avoids LeRobot's video decoding)::

    OUT/meta/info.json                          features, fps, splits, totals, path templates
    OUT/meta/stats.json                         min / max / mean / std / count / q01..q99 per feature
    OUT/meta/tasks.parquet                      task text (index) -> task_index
    OUT/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, frame range, stats
    OUT/data/chunk-000/file-000.parquet         one row per frame
    OUT/meta/aqf_export.json                    where it came from (our dataset's identity)

Mapping of a row: ``observation.images.front`` = frame, ``observation.state`` = world pose
(x, y, yaw), ``action`` = the next local-frame waypoint (the chunk's first step, x, y, cos yaw,
sin yaw), ``task`` = task text; extra columns ``instruction``, ``template``, ``direction``,
``action_chunk`` (H, 4), ``action_chunk_mask`` (H,) and ``time_s`` / ``sample_kind`` / ``source_episode_id``.
An episode's expert rows form LeRobot episodes in time order, one per run of consecutive samples
(the generator's cap on a template's share of rows leaves gaps); each recovery sample (a perturbed
pose with the expert's corrective chunk) is its own one-frame episode.

``fps`` is 1 / ``sample_every_s`` of the dataset's sampling. Expert rows of a run lie on the rollout at that
spacing (the last one, the stop sample, is the rollout's final pose), so a ``delta_timestamps``
query of ``observation.state`` at k / fps, turned into the frame of the current pose, gives the
chunk's waypoint at time k / fps: every waypoint when the data was sampled every
``waypoint_dt``, every second one at the default 1 s.
"""

from __future__ import annotations

import io
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from aqf.errors import AQFError, ConfigError
from aqf.io import atomic_write_json

CODEBASE_VERSION = "v3.0"
IMAGE_KEY = "observation.images.front"
CHUNK_FILE = "chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_FILE_SIZE_MB, DATA_FILE_SIZE_MB, CHUNKS_SIZE = 200, 100, 1000
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
ROBOT_TYPE = "aqf_unicycle_sim"
STATS_SIDE = 64
STRING_COLUMNS = ("instruction", "template", "direction", "sample_kind", "source_episode_id", "scene_id")


def lerobot_features(height: int, width: int, horizon: int) -> dict:
    """The ``features`` block of ``meta/info.json`` (LeRobot's own defaults last)."""
    one = [1]
    feats = {
        IMAGE_KEY: {"dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "yaw"]},
        "action": {"dtype": "float32", "shape": [4], "names": ["x", "y", "cos_yaw", "sin_yaw"]},
        "action_chunk": {"dtype": "float32", "shape": [horizon, 4], "names": None},
        "action_chunk_mask": {"dtype": "bool", "shape": [horizon], "names": None},
        "time_s": {"dtype": "float32", "shape": one, "names": None},
    }
    feats.update({k: {"dtype": "string", "shape": one, "names": None} for k in STRING_COLUMNS})
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64")):
        feats[k] = {"dtype": dt, "shape": one, "names": None}
    feats["index"] = {"dtype": "int64", "shape": one, "names": None}
    feats["task_index"] = {"dtype": "int64", "shape": one, "names": None}
    return feats


def _hf_features(feats: dict):
    """The Hugging Face ``datasets`` schema of the data parquet, as LeRobot builds it from ``feats``."""
    import datasets as ds

    out = {}
    for k, f in feats.items():
        shape, dt = f["shape"], f["dtype"]
        if dt == "image":
            out[k] = ds.Image()
        elif dt == "string":
            out[k] = ds.Value("string")
        elif shape == [1]:
            out[k] = ds.Value(dt)
        elif len(shape) == 1:
            out[k] = ds.Sequence(ds.Value(dt), length=shape[0])
        else:
            out[k] = ds.Array2D(tuple(shape), dt)
    return ds.Features(out)


def feature_stats(values: np.ndarray, is_image: bool = False) -> dict:
    """LeRobot's statistics of one feature over frames: images per channel in [0, 1] (shape (3, 1, 1)),
    other arrays per last-axis element; ``count`` is the number of frames."""
    v = np.asarray(values)
    n = len(v)
    if is_image:  # (N, H, W, 3) uint8 -> reduce over frames and pixels, keep channels
        x = v.astype(np.float64).reshape(n, -1, 3) / 255.0
        axes, keep = (0, 1), lambda a: np.asarray(a).reshape(3, 1, 1)
    else:
        x = v.astype(np.float64)
        x = x.reshape(n, -1) if x.ndim <= 2 else x.reshape(-1, x.shape[-1])
        axes, keep = (0,), np.asarray
    if is_image:
        flat = x.transpose(2, 0, 1).reshape(3, -1)
        qs = {f"q{int(round(q * 100)):02d}": keep(np.quantile(flat, q, axis=1)).tolist() for q in QUANTILES}
    else:
        qs = {f"q{int(round(q * 100)):02d}": keep(np.quantile(x, q, axis=0)).tolist() for q in QUANTILES}
    return {
        "min": keep(x.min(axis=axes)).tolist(),
        "max": keep(x.max(axis=axes)).tolist(),
        "mean": keep(x.mean(axis=axes)).tolist(),
        "std": keep(x.std(axis=axes)).tolist(),
        "count": [int(n)],
        **qs,
    }


def episode_order(episode_ids: list[str], kinds: list[str], times: list[float], every_s: float) -> list[list[int]]:
    """Row indices of each exported episode, in order of first appearance of the source episode:
    its expert rows in time order, cut where rows are missing (the generator caps a template's
    share of rows, so an episode can have gaps) into runs ``every_s`` apart, then each of its
    recovery rows alone. Within a run only the last row (the stop sample at the rollout's final pose)
    may follow its predecessor by less than ``every_s``."""
    expert: dict[str, list[int]] = {}
    recovery: dict[str, list[int]] = {}
    order: list[str] = []
    for i, (e, k) in enumerate(zip(episode_ids, kinds)):
        if e not in expert:
            expert[e], recovery[e] = [], []
            order.append(e)
        (expert if k == "expert" else recovery)[e].append(i)
    out = []
    for e in order:
        run: list[int] = []
        for i in sorted(expert[e], key=lambda i: times[i]):
            if run and times[i] - times[run[-1]] > every_s + 1e-6:
                out.append(run)
                run = []
            run.append(i)
        if run:
            out.append(run)
        out.extend([i] for i in recovery[e])
    return out


def dataset_fps(manifest: dict | None, fps: int | None) -> int:
    """The frame rate of the export: ``fps`` if given, else 1 / the dataset's ``sample_every_s``."""
    if fps is not None:
        if int(fps) < 1:
            raise ConfigError(f"fps must be >= 1, got {fps}")
        return int(fps)
    identity = (manifest or {}).get("identity", {})
    # generated datasets record it with their labeling, imported ones (import-habitat) at the top
    every = identity.get("labeling", {}).get("sampling", {}).get("sample_every_s", identity.get("sample_every_s"))
    if every is None:
        raise AQFError("the dataset's manifest records no sampling.sample_every_s: pass --fps")
    rate = 1.0 / float(every)
    if abs(rate - round(rate)) > 1e-6 or round(rate) < 1:
        raise AQFError(f"sample_every_s {every} gives a non-integer frame rate {rate:.4g}; pass --fps")
    return int(round(rate))


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise AQFError(f"output '{out}' exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise AQFError(f"output folder '{out}' is not empty; pass --force to replace it")


def _image_bytes(img) -> bytes:
    if isinstance(img, dict) and img.get("bytes"):
        return img["bytes"]
    from PIL import Image

    buf = io.BytesIO()
    (img if isinstance(img, Image.Image) else Image.fromarray(np.asarray(img))).save(buf, format="PNG")
    return buf.getvalue()


def export_lerobot(
    src: str | Path,
    out: str | Path,
    fps: int | None = None,
    force: bool = False,
    repo_id: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Writes the LeRobot v3.0 folder ``out`` from the dataset folder ``src``; returns a summary.
    The folder is built beside ``out`` and moved into place at the end, so an interrupted export
    leaves ``out`` as it was."""
    import datasets as ds
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    from aqf.data.store import load_dataset_dir

    src, out = Path(src), Path(out)
    _prepare_out(out, force)
    table, manifest = load_dataset_dir(src)
    if len(table) == 0:
        raise AQFError(f"dataset '{src}' has no rows to export")
    rate = dataset_fps(manifest, fps)
    raw = table.cast_column("image", ds.Image(decode=False))
    kinds = table["sample_kind"]
    episodes = episode_order(table["episode_id"], kinds, table["time_s"], 1.0 / rate)
    first = Image.open(io.BytesIO(_image_bytes(raw[0]["image"])))
    width, height = first.size
    horizon = int(np.asarray(table[0]["actions"]).shape[0])
    feats = lerobot_features(height, width, horizon)
    tasks: dict[str, int] = {}
    frames: dict[str, list] = {k: [] for k in feats}
    ep_rows = []
    # decoded frames for the statistics, subsampled to at most STATS_SIDE pixels a side (as LeRobot
    # downsamples images for its statistics)
    stride = max(1, int(np.ceil(max(height, width) / STATS_SIDE)))
    images = []
    index = 0
    for e_idx, rows in enumerate(episodes):
        start = index
        for f_idx, i in enumerate(rows):
            r = raw[i]
            task = r["task"]
            tasks.setdefault(task, len(tasks))
            chunk = np.asarray(r["actions"], dtype=np.float32)
            img = _image_bytes(r["image"])
            images.append(np.asarray(Image.open(io.BytesIO(img)).convert("RGB"))[::stride, ::stride])
            vals = {
                IMAGE_KEY: {"bytes": img, "path": None},
                "observation.state": np.asarray(r["pose"], dtype=np.float32).tolist(),
                "action": chunk[0].tolist(),
                "action_chunk": chunk.tolist(),
                "action_chunk_mask": [bool(m) for m in r["mask"]],
                "time_s": float(r["time_s"]),
                "instruction": r["instruction"],
                "template": r["template"],
                "direction": r["direction"],
                "sample_kind": r["sample_kind"],
                "source_episode_id": r["episode_id"],
                "scene_id": r["scene_id"],
                # the frame grid; the row's own time (the stop sample may fall between) is time_s
                "timestamp": f_idx / rate,
                "frame_index": f_idx,
                "episode_index": e_idx,
                "index": index,
                "task_index": tasks[task],
            }
            for k, v in vals.items():
                frames[k].append(v)
            index += 1
        ep_rows.append((e_idx, rows, start, index))
        if progress:
            progress(len(rows))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
        (tmp / "data" / "chunk-000").mkdir(parents=True)
        ds.Dataset.from_dict(frames, features=_hf_features(feats)).to_parquet(str(tmp / "data" / CHUNK_FILE))
        stat_arrays = {k: np.asarray(frames[k]) for k, f in feats.items() if f["dtype"] not in ("string", "image")}
        stat_arrays[IMAGE_KEY] = np.stack(images)
        stats = {k: feature_stats(v, k == IMAGE_KEY) for k, v in stat_arrays.items()}
        atomic_write_json(tmp / "meta" / "stats.json", stats)
        task_list = sorted(tasks, key=tasks.get)
        pd.DataFrame({"task_index": list(range(len(task_list)))}, index=task_list).to_parquet(
            tmp / "meta" / "tasks.parquet"
        )
        ep_table = []
        for e_idx, rows, a, b in ep_rows:
            rec = {
                "episode_index": e_idx,
                "tasks": [task_list[frames["task_index"][a]]],
                "length": b - a,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": a,
                "dataset_to_index": b,
            }
            for k, v in stat_arrays.items():
                for s, val in feature_stats(v[a:b], k == IMAGE_KEY).items():
                    rec[f"stats/{k}/{s}"] = val
            rec["meta/episodes/chunk_index"], rec["meta/episodes/file_index"] = 0, 0
            ep_table.append(rec)
        pq.write_table(pa.Table.from_pylist(ep_table), tmp / "meta" / "episodes" / CHUNK_FILE)
        identity = (manifest or {}).get("identity", {})
        split = str(identity.get("split") or "train")
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": len(ep_rows),
            "total_frames": index,
            "total_tasks": len(task_list),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_SIZE_MB,
            "video_files_size_in_mb": VIDEO_FILE_SIZE_MB,
            "fps": rate,
            "splits": {split: f"0:{len(ep_rows)}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": feats,
        }
        atomic_write_json(tmp / "meta" / "info.json", info)
        summary = {
            "source": str(src.resolve()),
            "repo_id": repo_id or f"local/{out.name}",
            "identity": identity,
            "episodes": len(ep_rows),
            "frames": index,
            "tasks": len(task_list),
            "fps": rate,
            "recovery_episodes": sum(1 for _, rows, _, _ in ep_rows if kinds[rows[0]] != "expert"),
        }
        atomic_write_json(tmp / "meta" / "aqf_export.json", summary)
        if out.exists():
            old = out.with_name(f".{out.name}.replaced")
            shutil.rmtree(old, ignore_errors=True)
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary
