"""The resumable stage runner of ``aqf reproduce``.

A study folder holds ``study.json`` (what the study is: its resolved config) and ``stages.json``
(which stages are complete, with their wall time and a small summary). A stage's own outputs are
written atomically by the stage; the runner marks it complete only after it returned, so a run
killed mid-stage repeats that stage on the next start (each stage also resumes internally where its
tool can: data shards, training checkpoints, evaluation blocks) and skips the complete ones.
"""

from __future__ import annotations

import datetime as _dt
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from aqf.errors import AQFError
from aqf.io import atomic_write_json, read_json
from aqf.run_folder import RunFolder

STUDY_FILE = "study.json"
STATE_FILE = "stages.json"


@dataclass(frozen=True)
class Stage:
    """One step of the study. ``key`` is stable across runs ("train/seed0/action_qformer-full_update");
    ``cost`` is the expected wall time in seconds (only for the ETA); ``run`` does the work and
    returns a small JSON-able summary kept in the state file. ``refresh``: run again, though
    complete, when a stage before it ran in this invocation (the report of a resumed study that
    gained stages)."""

    key: str
    title: str
    run: Callable[[], dict | None]
    cost: float = 1.0
    refresh: bool = False


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def open_study(root: str | Path, identity: dict, force: bool = False) -> Path:
    """Creates or reopens a study folder for ``identity`` (``{"config": ..., ...}``).

    A folder holding a study with another config is refused unless ``force``; then the old folder is
    moved aside to ``NAME.replaced-<time>`` (nothing is deleted) and a fresh one is started."""
    folder = RunFolder(
        root,
        STUDY_FILE,
        "a study with a different config",
        "pass --force to move it aside and start anew, or choose another --out",
        foreign_remedy="it is not a study folder: choose another --out or pass --force to move it aside",
    )
    try:
        if folder.check(identity, _config_only) is not None:
            return folder.root
    except AQFError:
        if not force:
            raise
        print(f"moved the previous folder to {folder.move_aside()}")
    folder.write({**identity, "created": _now()})
    return folder.root


def _config_only(old: dict, identity: dict) -> list[str]:
    from aqf.config import AQFConfig
    from aqf.typed_config import result_differences, to_dict

    return result_differences(old.get("config"), identity.get("config"), to_dict(AQFConfig()))


def read_state(root: str | Path) -> dict:
    f = Path(root) / STATE_FILE
    return read_json(f, "move the study folder aside or choose a new --out") if f.is_file() else {"stages": {}}


def _fmt(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def run_stages(root: str | Path, stages: list[Stage], echo: Callable[[str], None] = print) -> dict:
    """Runs the stages in order, skipping complete ones; returns the final state.

    Prints one line per stage with the elapsed time and an ETA; the ETA scales the remaining
    stages' expected cost by how fast the stages of this run went so far."""
    root = Path(root)
    keys = [s.key for s in stages]
    if len(set(keys)) != len(keys):
        raise AQFError("internal error: two stages share a key")
    state = read_state(root)
    done = state.setdefault("stages", {})
    todo, ran = [], False
    for s in stages:
        if not done.get(s.key, {}).get("complete") or (s.refresh and ran):
            todo.append(s)
            ran = True
    skipped = len(stages) - len(todo)
    if skipped:
        echo(f"resuming: {skipped} of {len(stages)} stages are complete and skipped")
    t_run, cost_run = 0.0, 0.0
    for i, st in enumerate(todo):
        n = skipped + i + 1
        remaining = sum(s.cost for s in todo[i:])
        speed = t_run / cost_run if cost_run > 0 else 1.0
        eta = f", ETA {_fmt(remaining * speed)}" if i else f", expected ~{_fmt(remaining)}"
        echo(f"[{n}/{len(stages)}] {st.title} (elapsed {_fmt(t_run)}{eta})")
        t0 = time.time()
        summary = st.run() or {}
        dt = time.time() - t0
        t_run += dt
        cost_run += st.cost
        done[st.key] = {
            "complete": True,
            "title": st.title,
            "seconds": round(dt, 1),
            "finished": _now(),
            "summary": summary,
        }
        atomic_write_json(root / STATE_FILE, state)
    echo(f"all {len(stages)} stages complete ({_fmt(t_run)} in this run)")
    return state


__all__ = ["Stage", "open_study", "read_state", "run_stages", "STUDY_FILE", "STATE_FILE"]
