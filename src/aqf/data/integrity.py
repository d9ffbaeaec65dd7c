"""Data that cannot rot silently: file checksums recorded when a dataset is written and verified
when it is loaded, action values range-checked at load, every image decoded by ``aqf data verify``,
and a writer lock on an output folder.

* **Checksums**: ``sha256`` of every ``data-*.arrow`` file, in the manifest (``checksums``) of an
  assembled dataset and in each shard's record. :func:`verify_checksums` names the first file that
  differs. Datasets written before checksums existed load as before (nothing to verify).
* **Rows**: :func:`check_actions` refuses non-finite actions and any value beyond
  ``data.dataset.max_abs_action`` (10 m by default), naming the row and its episode. Image decoding of
  every row costs about 1 ms per frame, so it runs in ``aqf data verify``, not on every load (the
  Habitat import checks each source frame as it reads it).
* **Lock**: :func:`writer_lock` holds an exclusive ``flock`` on ``.aqf-write.lock`` in the output
  folder; a second writer is refused at once, naming the folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
from pathlib import Path
from typing import Iterator

import numpy as np

from aqf.errors import AQFError

LOCK_FILE = ".aqf-write.lock"
CHUNK = 4 * 2**20


class DataIntegrityError(AQFError):
    """A dataset whose files or rows are not what was written (the text names the file or row)."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def file_checksums(folder: str | os.PathLike) -> dict[str, str]:
    """``{file name: sha256}`` of the arrow data files of a saved dataset folder."""
    return {p.name: sha256_file(p) for p in sorted(Path(folder).glob("data-*.arrow"))}


def verify_checksums(folder: str | os.PathLike, recorded: dict[str, str] | None, where: str) -> None:
    """Refuses a folder whose arrow files differ from ``recorded`` (None: nothing was recorded)."""
    if not recorded:
        return
    actual = {p.name for p in Path(folder).glob("data-*.arrow")}
    missing = sorted(set(recorded) - actual)
    extra = sorted(actual - set(recorded))
    if missing or extra:
        raise DataIntegrityError(
            f"{where}: data files differ from the recorded ones (missing {missing or 'none'}, "
            f"unrecorded {extra or 'none'}); regenerate it"
        )
    for name, digest in sorted(recorded.items()):
        if sha256_file(Path(folder) / name) != digest:
            raise DataIntegrityError(
                f"{where}: '{name}' does not match its recorded checksum (changed or corrupted "
                "after it was written); regenerate it"
            )


def _episode_of(table, i: int) -> str:
    """Row ``i``'s episode id, read without decoding the row's image."""
    return str(table.select_columns(["episode_id"])[i]["episode_id"]) if "episode_id" in table.column_names else "?"


def check_actions(table, where: str, max_abs: float) -> None:
    """Every action chunk finite and within ``[-max_abs, max_abs]``; the error names the first bad row."""
    if len(table) == 0:
        return
    acts = np.asarray(table.with_format("numpy")["actions"], dtype=np.float64)
    with np.errstate(invalid="ignore"):  # NaN compares False here; isfinite catches it
        bad = ~np.isfinite(acts).all(axis=(1, 2)) | (np.abs(acts) > max_abs).any(axis=(1, 2))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        row = acts[i]
        worst = "non-finite" if not np.isfinite(row).all() else f"|value| up to {np.abs(row).max():.3g}"
        ep = _episode_of(table, i)
        raise DataIntegrityError(
            f"{where}: row {i} (episode {ep}) has actions outside [-{max_abs:g}, {max_abs:g}] "
            f"({worst}; {int(bad.sum())} such row(s)); set data.dataset.max_abs_action if "
            "that is meant"
        )


def check_images(table, where: str, progress=None) -> int:
    """Decodes every row's image; the error names the first row that does not decode. Returns the rows."""
    from datasets import Image as ImageFeature
    from PIL import Image

    raw = table.cast_column("image", ImageFeature(decode=False))
    for i, cell in enumerate(raw["image"]):
        data = (cell or {}).get("bytes")
        if data is None and (cell or {}).get("path"):
            data = Path(cell["path"]).read_bytes()
        try:
            with Image.open(io.BytesIO(data or b"")) as im:
                im.load()
        except Exception as exc:  # PIL raises assorted types on garbage (even AttributeError)
            ep = _episode_of(table, i)
            raise DataIntegrityError(
                f"{where}: row {i} (episode {ep}) has an image that cannot be decoded "
                f"({type(exc).__name__}: {str(exc)[:120]})"
            ) from None
        if progress is not None:
            progress(1)
    return len(table)


@contextlib.contextmanager
def writer_lock(folder: str | os.PathLike) -> Iterator[None]:
    """An exclusive lock on ``folder`` for one writer (``fcntl.flock``; released on exit or death)."""
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DataIntegrityError(
                f"'{folder}' is being written by another process; wait for it to finish or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        os.close(fd)


__all__ = [
    "DataIntegrityError",
    "LOCK_FILE",
    "file_checksums",
    "verify_checksums",
    "check_actions",
    "check_images",
    "writer_lock",
    "sha256_file",
]
