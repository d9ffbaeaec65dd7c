"""On-disk datasets: the schema, atomically written shards, validation and final assembly.

Layout of a dataset directory ``DIR``::

    DIR/aqf_dataset.json        manifest: what the dataset is (split, seed, config digest, ...) and its state
    DIR/episodes.json.gz        the episodes it was made from (Habitat ObjectNav layout)
    DIR/shards/shard-00003/     one finished shard (a `datasets` save_to_disk folder), renamed into place
    DIR/shards/episodes-00003.json.gz
                                that shard's episodes, written before it is built (generation streams
                                shard by shard; see :mod:`aqf.data.episode_stream`)
    DIR/data-*.arrow, state.json, dataset_info.json
                                the assembled dataset, written when every shard is done
                                (``datasets.load_from_disk(DIR)`` loads it)
    DIR/README.md, DIR/samples.png
                                the dataset card and its sample grid

A shard is written to a hidden temporary folder and renamed, so after a kill a shard is either
complete or absent; re-running skips complete shards. The shards folder is removed only after the
assembled dataset and the manifest marked ``complete`` are in place.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

from aqf.data.chunks import DEFAULT_HORIZON
from aqf.data.integrity import (
    LOCK_FILE,
    DataIntegrityError,
    check_actions,
    check_images,
    file_checksums,
    verify_checksums,
)
from aqf.errors import AQFError
from aqf.io import atomic_write_json
from aqf.run_folder import RunFolder

MANIFEST = "aqf_dataset.json"
FORMAT = "aqf-objectnav-samples"
FORMAT_VERSION = 1


class DatasetFileError(AQFError):
    """A dataset directory, shard or file is missing, corrupt or not what was expected."""


def _datasets():
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")  # never reach for the hub
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import datasets

    datasets.disable_progress_bars()  # our own progress bars report instead
    return datasets


def features(horizon: int = DEFAULT_HORIZON):
    """The row schema. Arrays have fixed shapes: actions (H, 4), mask and progress (H,), pose (3,)."""
    ds = _datasets()
    V, L = ds.Value, ds.List
    return ds.Features(
        {
            "image": ds.Image(),
            "task": V("string"),
            "instruction": V("string"),
            "template": V("string"),
            "family": V("string"),
            "direction": V("string"),
            "motion": V("string"),
            "label_source": V("string"),
            "actions": ds.Array2D((horizon, 4), "float32"),
            "mask": L(V("bool"), length=horizon),
            "progress": L(V("float32"), length=horizon),
            "progress_now": V("float32"),
            "episode_id": V("string"),
            "scene_id": V("string"),
            "split": V("string"),
            "domain": V("string"),
            "scenario": V("string"),
            "object_category": V("string"),
            "sample_kind": V("string"),
            "step": V("int32"),
            "time_s": V("float32"),
            "pose": L(V("float64"), length=3),
            "visible_objects": L(
                {
                    "object_id": V("int32"),
                    "category": V("string"),
                    "color": V("string"),
                    "box": L(V("int32"), length=4),
                    "pixels": V("int32"),
                    "distance": V("float32"),
                    "bearing": V("float32"),
                }
            ),
        }
    )


def config_digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def read_manifest(root: Path) -> dict | None:
    """The dataset's manifest, None when there is none; a corrupt or foreign one is an error."""
    p = Path(root) / MANIFEST
    if not p.exists():
        return None
    try:
        m = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetFileError(f"manifest '{p}' is corrupt ({exc}); it is not a dataset this tool wrote") from None
    _check_manifest(m, p)
    return m


def _check_manifest(m, p: Path) -> None:
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise DatasetFileError(f"'{p}' is not an {FORMAT} manifest")


def _identity_differences(manifest: dict, identity: dict) -> list[str]:
    old = manifest.get("identity", {})
    return [
        f"{k}: {old.get(k)!r} on disk vs {identity.get(k)!r} requested"
        for k in sorted(set(identity) | set(old))
        if identity.get(k) != old.get(k)
    ]


def dataset_folder(root: Path) -> RunFolder:
    return RunFolder(
        root,
        MANIFEST,
        "a different dataset",
        "choose another --out or delete it",
        error=DatasetFileError,
        validate=lambda m: _check_manifest(m, Path(root) / MANIFEST),
    )


def prepare_output(root: Path, identity: dict) -> dict | None:
    """Checks that ``root`` is empty, or holds this same dataset (returns its manifest then).

    ``identity`` is what makes two generations the same dataset (split, seed, episodes, config
    digest, ...); any difference is an error that names the differing keys, and nothing is touched.
    """
    return dataset_folder(root).check(identity, _identity_differences, foreign_ok=(".gitkeep", LOCK_FILE))


def write_manifest(root: Path, identity: dict, **state) -> None:
    atomic_write_json(
        Path(root) / MANIFEST, {"format": FORMAT, "format_version": FORMAT_VERSION, "identity": identity, **state}
    )


def shard_dir(root: Path, index: int) -> Path:
    return Path(root) / "shards" / f"shard-{index:05d}"


def write_shard(root: Path, index: int, rows: dict[str, list], horizon: int, meta: dict) -> int:
    """Writes one shard atomically (temporary folder + rename); returns its row count."""
    ds = _datasets()
    final = shard_dir(root, index)
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}"
    final.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        table = ds.Dataset.from_dict(rows, features=features(horizon))
        table.save_to_disk(str(tmp))
        atomic_write_json(
            tmp / "aqf_shard.json", {"index": index, "rows": len(table), **meta, "checksums": file_checksums(tmp)}
        )
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return len(table)


def clean_partial_shards(root: Path) -> None:
    """Removes temporary folders left by a killed run (never a finished shard)."""
    d = Path(root) / "shards"
    if d.is_dir():
        for p in d.iterdir():
            if p.name.startswith(".") and ".tmp-" in p.name:
                shutil.rmtree(p, ignore_errors=True)


def load_checked(path: Path, horizon: int, what: str, rows: int | None = None):
    """Loads a saved dataset folder and checks its schema (and row count); errors name the file."""
    ds = _datasets()
    path = Path(path)
    try:
        table = ds.load_from_disk(str(path))
    except FileNotFoundError as exc:
        raise DatasetFileError(f"{what} '{path}' is incomplete: {exc.filename or exc} is missing") from None
    except Exception as exc:  # arrow raises assorted errors on truncated or corrupt files
        raise DatasetFileError(f"{what} '{path}' is corrupt or truncated: {type(exc).__name__}: {exc}") from None
    if not isinstance(table, ds.Dataset):
        raise DatasetFileError(f"{what} '{path}' holds a DatasetDict, expected one dataset")
    expected = features(horizon)
    if table.features != expected:
        got, want = set(table.features), set(expected)
        detail = (
            f"missing columns {sorted(want - got)}"
            if want - got
            else f"unexpected columns {sorted(got - want)}"
            if got - want
            else "columns "
            + ", ".join(sorted(k for k in want if table.features[k] != expected[k]))
            + " have other types"
        )
        raise DatasetFileError(f"{what} '{path}' does not match the sample schema: {detail}")
    if rows is not None and len(table) != rows:
        raise DatasetFileError(f"{what} '{path}' has {len(table)} rows, its record says {rows}")
    return table


PROMPT_COLUMNS = ("task", "instruction")  # the text a row puts into the model's prompt and target


def check_prompt_columns(table, where: str) -> None:
    """Refuses rows whose task or instruction holds a special token (:mod:`aqf.text_rules`)."""
    from aqf.text_rules import SpecialTokenError, check_plain_text

    for col in PROMPT_COLUMNS:
        for i, text in enumerate(table[col]):
            try:
                check_plain_text(text or "", f"row {i} column '{col}'")
            except SpecialTokenError as exc:
                raise DatasetFileError(f"{where}: {exc}") from None


def shard_meta(root: Path, index: int) -> dict:
    """The record a finished shard carries (episodes, candidates, skipped episodes)."""
    rec = shard_dir(root, index) / "aqf_shard.json"
    try:
        return json.loads(rec.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetFileError(f"shard record '{rec}' is missing or corrupt ({type(exc).__name__})") from None


def finished_shard(root: Path, index: int, horizon: int):
    """The finished shard ``index`` (validated), or None if it has not been written yet."""
    d = shard_dir(root, index)
    if not d.exists():
        return None
    try:
        meta = shard_meta(root, index)
        rows = int(meta["rows"])
    except (DatasetFileError, KeyError, TypeError, ValueError) as exc:
        raise DatasetFileError(f"shard '{d}' has no valid record ({exc}); delete it to regenerate that shard") from None
    try:
        verify_checksums(d, meta.get("checksums"), f"shard '{d}'")
        return load_checked(d, horizon, "shard", rows)
    except (DatasetFileError, DataIntegrityError) as exc:
        raise DatasetFileError(f"{exc}; delete '{d}' to regenerate that shard") from None


def assemble(root: Path, n_shards: int, horizon: int):
    """Concatenates the finished shards in order into the dataset at ``root`` (``load_from_disk``-able).

    The new arrow files and dataset_info.json are moved in first and state.json last, so a kill
    leaves either the previous state or the complete dataset; the shards are kept for the caller
    to remove once the manifest says complete.
    """
    ds = _datasets()
    root = Path(root)
    parts = []
    for i in range(n_shards):
        t = finished_shard(root, i, horizon)
        if t is None:
            raise DatasetFileError(f"cannot assemble '{root}': shard {i} is missing")
        parts.append(t)
    table = (
        ds.concatenate_datasets(parts)
        if parts
        else ds.Dataset.from_dict({k: [] for k in features(horizon)}, features=features(horizon))
    )
    tmp = root / ".assemble-tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    table.save_to_disk(str(tmp), num_shards=max(1, n_shards) if len(table) >= max(1, n_shards) else 1)
    for old in root.glob("data-*.arrow"):
        old.unlink()
    names = sorted(p.name for p in tmp.iterdir())
    for name in names:
        if name != "state.json":
            os.replace(tmp / name, root / name)
    os.replace(tmp / "state.json", root / "state.json")
    shutil.rmtree(tmp, ignore_errors=True)
    return load_checked(root, horizon, "dataset", len(table))


def remove_shards(root: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        shutil.rmtree(Path(root) / "shards")


def load_dataset_dir(root: str | os.PathLike, horizon: int | None = None, max_abs_action: float = 10.0):
    """Loads a finished dataset directory with schema checks, its recorded checksums verified, its
    actions range-checked (:mod:`aqf.data.integrity`), its prompt texts checked
    (:mod:`aqf.text_rules`) and every image decoded. Errors name the file or row and the problem.
    Shards get only the file checks: their rows are checked once, in the assembled dataset."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetFileError(f"dataset directory '{root}' does not exist")
    m = read_manifest(root)
    if m is not None and m.get("state") != "complete":
        raise DatasetFileError(
            f"dataset '{root}' is not finished (state {m.get('state')!r}); re-run the command that makes it to resume"
        )
    if not (root / "state.json").exists():
        raise DatasetFileError(f"'{root}' holds no assembled dataset (state.json is missing)")
    if horizon is None:
        horizon = int((m or {}).get("identity", {}).get("horizon", DEFAULT_HORIZON))
    verify_checksums(root, (m or {}).get("checksums"), f"dataset '{root}'")
    table = load_checked(root, horizon, "dataset", (m or {}).get("rows"))
    check_actions(table, f"dataset '{root}'", max_abs_action)
    check_prompt_columns(table, f"dataset '{root}'")
    # every frame decoded (about 1 ms each): checksums prove the bytes are the ones written, not that
    # the writer (another tool, an older release) wrote images that decode
    check_images(table, f"dataset '{root}'")
    return table, m
