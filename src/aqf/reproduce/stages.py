"""The resumable stage runner of ``aqf reproduce``.

A study folder holds ``study.json`` (what the study is: its resolved config) and ``stages.json``
(which stages are complete, with their wall time and a small summary). A stage's own outputs are
written atomically by the stage; the runner marks it complete only after it returned, so a run
killed mid-stage repeats that stage on the next start (each stage also resumes internally where its
tool can: data shards, training checkpoints, evaluation blocks) and skips the complete ones.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from aqf.errors import AQFError
from aqf.io import remove_stale_temporaries
from aqf.reproduce.stage_state import (
    STATE_FILE,
    STUDY_FILE,
    Stage,
    fmt_seconds,
    now,
    read_state,
    record_stage,
)
from aqf.run_folder import RunFolder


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
    folder.write({**identity, "created": now()})
    return folder.root


def _config_only(old: dict, identity: dict) -> list[str]:
    from aqf.config import AQFConfig
    from aqf.typed_config import result_differences, to_dict

    return result_differences(old.get("config"), identity.get("config"), to_dict(AQFConfig()))


def run_stages(
    root: str | Path,
    stages: list[Stage],
    echo: Callable[[str], None] = print,
    jobs: int = 1,
    worker: Callable[[str, Path], list[str]] | None = None,
) -> dict:
    """Runs the stages in order, skipping complete ones; returns the final state.

    Prints one line per stage with the elapsed time and an ETA; the ETA scales the remaining
    stages' expected cost by how fast the stages of this run went so far.

    ``jobs`` > 1 runs up to that many stages at once, each in its own process started from
    ``worker(key, summary_path)`` (the command line that runs stage ``key`` and writes its summary
    there), a stage starting once the stages it ``needs`` are complete
    (:func:`aqf.reproduce.lanes.run_in_lanes`)."""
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
    if todo:
        # a killed run (SIGKILL runs no cleanup) leaves its half-written temporaries; this run owns
        # the folder and starts its stage processes only after this
        stale = remove_stale_temporaries(root)
        if stale:
            echo(f"removed {len(stale)} half-written temporary file(s) that an interrupted run left")
        # this run's wall time (stages side by side under --jobs sum to more than it)
        state.setdefault("runs", []).append(
            {"started": now(), "started_unix": time.time(), "jobs": jobs, "seconds": 0.0}
        )
    if skipped:
        echo(f"resuming: {skipped} of {len(stages)} stages are complete and skipped")
    if jobs > 1 and todo:
        if worker is None:
            raise AQFError("internal error: jobs > 1 needs a worker command for the stages")
        from aqf.reproduce.lanes import run_in_lanes

        t0 = time.time()
        t_stages = run_in_lanes(root, stages, todo, state, jobs, worker, echo)
        # wall time and summed stage time differ by the overlap: report both, named
        echo(
            f"all {len(stages)} stages complete ({fmt_seconds(time.time() - t0)} in this run; "
            f"{fmt_seconds(t_stages)} of stage time, up to {jobs} at once)"
        )
        return state
    t_run, cost_run = 0.0, 0.0
    for i, st in enumerate(todo):
        n = skipped + i + 1
        remaining = sum(s.cost for s in todo[i:])
        speed = t_run / cost_run if cost_run > 0 else 1.0
        eta = f", ETA {fmt_seconds(remaining * speed)}" if i else f", expected ~{fmt_seconds(remaining)}"
        echo(f"[{n}/{len(stages)}] {st.title} (elapsed {fmt_seconds(t_run)}{eta})")
        t0 = time.time()
        summary = st.run() or {}
        dt = time.time() - t0
        t_run += dt
        cost_run += st.cost
        record_stage(root, state, st, dt, summary)
    echo(f"all {len(stages)} stages complete ({fmt_seconds(t_run)} in this run)")
    return state


__all__ = ["Stage", "open_study", "read_state", "record_stage", "run_stages", "fmt_seconds", "STUDY_FILE", "STATE_FILE"]
