"""Atomic file output: a file is either fully written or not there at all."""

from __future__ import annotations

import contextlib
import gzip
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterator

from aqf.errors import AQFError


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Creates ``path`` (and parents) and checks it is writable; raises AQFError naming it otherwise."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AQFError(f"output path '{p}' cannot be created: {exc.strerror or exc}") from None
    if not p.is_dir():
        raise AQFError(f"output path '{p}' exists and is not a directory")
    if not os.access(p, os.W_OK | os.X_OK):
        raise AQFError(f"output path '{p}' is not writable")
    return p


def check_writable_file(path: str | os.PathLike) -> Path:
    """Checks, before any work, that a file can later be written at ``path``: its folder is created
    and a probe file written and removed there (``os.access`` says yes to root even on ``/proc``)."""
    target = Path(path)
    if target.is_dir():
        raise AQFError(f"output file '{target}' is a directory")
    parent = ensure_writable_dir(target.parent)
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".probe", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise AQFError(f"output file '{target}' cannot be written: {exc.strerror or exc}") from None
    return target


# the temporaries' names: `.{stem}.aqf-tmp-XXXXXXXX{suffix}` (atomic_path) and
# `.{name}.tmp-XXXXXXXX` (atomic_dir), XXXXXXXX being tempfile's 8 random characters. A SIGKILL runs no
# cleanup, so a killed job leaves them; remove_stale_temporaries finds them by these names.
TEMP_MARK = "aqf-tmp-"
_DIR_MARK = "tmp-"
_STALE_FILE = re.compile(r"^\..+\." + re.escape(TEMP_MARK) + r"[a-z0-9_]{8}(\..+)?$")
_STALE_DIR = re.compile(r"^\..+\." + re.escape(_DIR_MARK) + r"[a-z0-9_]{8}$")


def remove_stale_temporaries(root: str | os.PathLike) -> list[Path]:
    """Removes, under ``root``, the half-written temporaries of :func:`atomic_path` and
    :func:`atomic_dir` that a killed process left (what it had renamed into place is kept); returns
    what it removed. Call it only where no other process is writing under ``root``."""
    import shutil

    removed: list[Path] = []
    for parent, dirs, files in os.walk(root):
        for d in [d for d in dirs if _STALE_DIR.match(d)]:
            shutil.rmtree(Path(parent) / d, ignore_errors=True)
            removed.append(Path(parent) / d)
            dirs.remove(d)
        for f in files:
            if _STALE_FILE.match(f):
                with contextlib.suppress(FileNotFoundError):
                    (Path(parent) / f).unlink()
                    removed.append(Path(parent) / f)
    return sorted(removed)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path next to ``path``; renames it over ``path`` only if the block succeeds.

    The temporary name keeps the real suffix so that writers choosing a format by extension
    (imageio, PIL) still work.
    """
    target = Path(path)
    ensure_writable_dir(target.parent)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{target.stem}.{TEMP_MARK}", suffix="".join(target.suffixes) or ".tmp", dir=target.parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary folder next to ``path`` (which must be absent or an empty folder) and
    renames it to ``path`` only if the block succeeds; otherwise it is removed, so a failed write
    (a full disk, a crash) leaves nothing that blocks a re-run."""
    import shutil

    target = Path(path)
    ensure_writable_dir(target.parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.{_DIR_MARK}", dir=target.parent))
    try:
        yield tmp
        if target.is_dir():
            target.rmdir()  # empty (checked by the caller); rename needs it gone or empty
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> Path:
    text = json.dumps(obj, indent=indent, sort_keys=False)
    data = text.encode("utf-8")
    if str(path).endswith(".gz"):
        data = gzip.compress(data, mtime=0)  # mtime=0: same content -> same bytes
    return atomic_write_bytes(path, data)


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The rows of a JSON-lines file; a line that is not JSON (a log cut by a kill) is an error naming it."""
    rows = []
    with open(path) as fh:
        for i, line in enumerate(fh, 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    raise AQFError(f"'{path}' line {i} is not JSON (a truncated log?)") from None
    return rows


def read_json(path: str | os.PathLike, remedy: str = "") -> Any:
    """A JSON file's value; a missing or unreadable one is an error naming it (and ``remedy``)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise AQFError(f"'{path}' is unreadable ({exc}){'; ' + remedy if remedy else ''}") from None
