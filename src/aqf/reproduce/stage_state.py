"""What a study's stages are and how their completion is recorded (``stages.json``): the
:class:`Stage`, the state file's reading and writing. The runners are :mod:`aqf.reproduce.stages`
(one stage after another) and :mod:`aqf.reproduce.lanes` (``--jobs``: side by side)."""

from __future__ import annotations

import datetime as _dt
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from aqf.errors import AQFError
from aqf.io import atomic_write_json, read_json

STUDY_FILE = "study.json"
STATE_FILE = "stages.json"


@dataclass(frozen=True)
class Stage:
    """One step of the study. ``key`` is stable across runs ("train/seed0/action_qformer-full_update");
    ``cost`` is the expected wall time in seconds (only for the ETA); ``run`` does the work and
    returns a small JSON-able summary kept in the state file. ``refresh``: run again, though
    complete, when a stage before it ran in this invocation (the report of a resumed study that
    gained stages). ``needs``: the keys of the stages whose outputs it reads (``None``: every stage
    before it); ``aqf reproduce --jobs N`` uses it to run stages side by side, ``--until`` to keep
    what a stage reads. ``after``: stages it does not read but waits for under ``--jobs`` when they
    are part of the run (an order, for the threads: see :func:`stage_order`)."""

    key: str
    title: str
    run: Callable[[], dict | None]
    cost: float = 1.0
    refresh: bool = False
    needs: tuple[str, ...] | None = None
    after: tuple[str, ...] = ()


def stage_needs(stages: list[Stage]) -> dict[str, tuple[str, ...]]:
    """Each stage's direct needs by key, ``needs=None`` resolved to every stage planned before it;
    a stage that needs one not planned before it is an internal error."""
    keys = [s.key for s in stages]
    out = {}
    for i, s in enumerate(stages):
        needs = tuple(keys[:i]) if s.needs is None else s.needs
        unknown = [k for k in needs if k not in keys[:i]]
        if unknown:
            raise AQFError(f"internal error: stage '{s.key}' needs {unknown}, which are not planned before it")
        out[s.key] = needs
    return out


def stage_order(stages: list[Stage]) -> dict[str, tuple[str, ...]]:
    """Each stage's direct predecessors under ``--jobs``: its needs, then the stages of its
    ``after`` that are part of ``stages`` (``--until`` may have left them out)."""
    needs, planned = stage_needs(stages), {s.key for s in stages}
    return {s.key: needs[s.key] + tuple(k for k in s.after if k in planned and k not in needs[s.key]) for s in stages}


def stages_until(stages: list[Stage], key: str) -> list[Stage]:
    """The stage ``key`` and every stage it needs, directly or not, in plan order (``aqf reproduce
    --until KEY``: e.g. ``backbone`` keeps the data splits, the vision tower and the backbone)."""
    needs = stage_needs(stages)
    if key not in needs:
        raise AQFError(f"--until: this study's plan has no stage '{key}' (its stages: {', '.join(needs)})")
    keep, todo = set(), [key]
    while todo:
        k = todo.pop()
        if k not in keep:
            keep.add(k)
            todo.extend(needs[k])
    return [s for s in stages if s.key in keep]


def now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def read_state(root: str | Path) -> dict:
    f = Path(root) / STATE_FILE
    return read_json(f, "move the study folder aside or choose a new --out") if f.is_file() else {"stages": {}}


def fmt_seconds(seconds: float) -> str:
    """``m:ss``, or ``h:mm:ss`` from an hour."""
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def record_stage(root: Path, state: dict, stage: Stage, seconds: float, summary: dict) -> None:
    """Marks ``stage`` complete in ``state`` and writes the state file (atomically); the wall time
    of this run of the stages (``state["runs"][-1]``) is brought up to now."""
    runs = state.get("runs")
    if runs and "started_unix" in runs[-1]:
        runs[-1]["seconds"] = round(time.time() - runs[-1]["started_unix"], 1)
    state.setdefault("stages", {})[stage.key] = {
        "complete": True,
        "title": stage.title,
        "seconds": round(seconds, 1),
        "finished": now(),
        "summary": summary,
    }
    atomic_write_json(root / STATE_FILE, state)


__all__ = [
    "Stage",
    "stage_needs",
    "stage_order",
    "stages_until",
    "now",
    "read_state",
    "record_stage",
    "fmt_seconds",
    "STUDY_FILE",
    "STATE_FILE",
]
