"""A resumable output folder that remembers what made it: one JSON record inside it, checked before
any work, so re-running a command continues the same job and a different job is refused with the
differing keys named (nothing in the folder is touched then). Used by data generation, both
trainers, evaluation and ``aqf reproduce``; each names its record and its wording.

    folder = RunFolder(out, "run.json", mismatch="a run with a different config or data",
                       remedy="choose a new --out (resuming it would mix two runs)")
    old = folder.check(record, differences=config_differences)      # None: a new folder
    ...                                                              # expensive set-up
    folder.write(record)
"""

from __future__ import annotations

import datetime as _dt
import json
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from aqf.errors import AQFError
from aqf.io import atomic_write_json, ensure_writable_dir

Differences = Callable[[dict, dict], list[str]]


def config_differences(a, b, prefix: str = "", defaults=None) -> list[str]:
    """``"dotted.key: old -> new"`` for every leaf where two nested mappings differ.

    ``defaults`` (optional, nested like ``b``): the schema's default values. A key that the old
    mapping ``a`` lacks while ``b`` holds its default is no difference: a field added to the config
    since ``a`` was recorded, whose default keeps the behaviour the old run had."""
    if isinstance(a, dict) and isinstance(b, dict):
        known = defaults if isinstance(defaults, dict) else {}
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a and k in known and b.get(k) == known[k]:
                continue
            out += config_differences(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k), known.get(k))
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        a, b = list(a), list(b)
    return [] if a == b else [f"{prefix}: {a!r} -> {b!r}"]


@dataclass
class RunFolder:
    """``root`` holds one job, described by ``root/record``. ``mismatch`` completes "'DIR' holds ...
    (differences)" and ``remedy`` says what to do then; ``foreign_remedy`` what to do with a
    non-empty folder that has no record; ``error`` is the exception type raised; ``validate``
    (optional) checks a record that was read and raises ``error`` for one this tool did not write."""

    root: Path
    record: str
    mismatch: str
    remedy: str
    error: type[Exception] = AQFError
    foreign_remedy: str = "choose an empty or new --out"
    validate: Callable[[dict], None] | None = None

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    @property
    def record_path(self) -> Path:
        return self.root / self.record

    def read(self) -> dict | None:
        """The record, None when there is none; an unreadable one is an error naming it."""
        if not self.record_path.is_file():
            return None
        try:
            record = json.loads(self.record_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise self.error(
                f"record '{self.record_path}' is unreadable ({type(exc).__name__}); move the folder aside or "
                "choose another --out"
            ) from None
        if self.validate is not None:
            self.validate(record)
        return record

    def check(
        self,
        identity: dict,
        differences: Differences = config_differences,
        foreign_ok: Iterable[str] | None = (".gitkeep",),
    ) -> dict | None:
        """The record of the job this folder holds when it is ``identity``'s (None: an empty or new
        folder); another job is refused with the first differences, and a non-empty folder without a
        record (names in ``foreign_ok`` aside; None: any) is refused too. Nothing is written."""
        if self.root.exists() and not self.root.is_dir():
            raise self.error(f"output '{self.root}' exists and is not a directory; choose another --out")
        old = self.read()
        if old is not None:
            diffs = differences(old, identity)
            if diffs:
                more = "; ..." if len(diffs) > 5 else ""
                raise self.error(f"'{self.root}' holds {self.mismatch} ({'; '.join(diffs[:5])}{more}); {self.remedy}")
            return old
        if foreign_ok is None:
            return None
        allowed = set(foreign_ok)
        if self.root.is_dir() and any(p.name not in allowed for p in self.root.iterdir()):
            raise self.error(
                f"output directory '{self.root}' is not empty and holds no {self.record}; {self.foreign_remedy}"
            )
        return None

    def write(self, record: dict) -> Path:
        """Creates the folder if needed and writes the record atomically."""
        ensure_writable_dir(self.root)
        return atomic_write_json(self.record_path, record)

    def move_aside(self) -> Path:
        """Renames the folder to ``NAME.replaced-<time>`` (nothing is deleted); returns the new path."""
        aside = self.root.with_name(f"{self.root.name}.replaced-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}")
        shutil.move(str(self.root), str(aside))
        return aside


__all__ = ["RunFolder", "config_differences"]
