"""Independent study stages side by side (``aqf reproduce --jobs N``).

Each stage runs in its own process (the worker command line: ``aqf reproduce ... --run-stage KEY``),
so two trainings share the CPU's cores instead of one using them all: on the 2-core machine two
1-thread policy trainings finished in 108 s where one 2-thread training took 71-86 s (1.5x the
throughput; docs/measured.md). A stage starts once the stages it ``needs`` are complete; it gets
``cores // jobs`` torch threads where the plan lets another stage run beside it, else every core
(the backbone stage, the tables, the analysis, the report). Phase 1 of the vision tower shares
too: given both cores beside the data splits' worker processes, it oversubscribed the 2-core
machine (data/train 3:46 instead of 1:53, phase 1 10:10 instead of 5:52 in the demo). The
threads follow from the plan, not from timing, so the same study and ``--jobs`` reproduce the
same numbers. Only this parent process writes the state file:
a worker writes its summary to its own file and the parent records the stage after the worker
exited cleanly, so a killed run repeats only the stages that were running (each resumes inside,
as in a run without ``--jobs``). A worker dies with its parent (Linux), so a restarted study never
runs beside an orphan of the last one. Threads change the order of floating-point sums, so a run
with ``--jobs`` agrees with one without to rounding, not bit for bit.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable

from aqf.errors import AQFError
from aqf.io import read_json
from aqf.reproduce.stage_state import Stage, fmt_seconds, record_stage, stage_order

LOG_DIR = Path("logs") / "stages"


def stage_log_name(key: str) -> str:
    """The file name a stage's worker writes to ("train/seed0/x" -> "train__seed0__x")."""
    return key.replace("/", "__")


def _die_with_parent_hook():
    """A function for ``Popen(preexec_fn=...)`` that makes the child die with this process
    (Linux's PR_SET_PDEATHSIG), or None elsewhere. libc is loaded here, in the parent, so that
    between fork and exec the child only makes the one C call (nothing to import or lock)."""
    if not sys.platform.startswith("linux"):
        return None  # an orphaned worker finishes its stage (its outputs are written atomically)
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
        return None
    return lambda: prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _threads(stages: list[Stage], needs: dict[str, tuple[str, ...]], cores: int, jobs: int) -> dict[str, int]:
    """Each stage's torch threads: ``cores // jobs`` where another stage can run beside it
    (neither needs the other, directly or not), else ``cores``."""
    before: dict[str, set[str]] = {}
    for s in stages:
        before[s.key] = set(needs[s.key]).union(*(before[k] for k in needs[s.key]))
    after: dict[str, set[str]] = {k: set() for k in before}
    for k, ancestors in before.items():
        for a in ancestors:
            after[a].add(k)
    keys, share = set(before), max(1, cores // jobs)
    return {k: share if keys - before[k] - after[k] - {k} else cores for k in before}


def _tail(path: Path, lines: int = 15) -> str:
    """The last non-empty lines of a worker's log (progress bars' carriage returns as line ends)."""
    try:
        text = path.read_text(errors="replace").replace("\r", "\n")
    except OSError:
        return ""
    return "\n".join([line for line in text.splitlines() if line.strip()][-lines:])


@dataclass
class _Running:
    """A stage's worker process: its log (open for the worker's output) and summary file."""

    stage: Stage
    proc: subprocess.Popen
    log: Path
    summary: Path
    log_file: IO[str]
    t0: float = field(default_factory=time.time)


def run_in_lanes(
    root: Path,
    stages: list[Stage],
    todo: list[Stage],
    state: dict,
    jobs: int,
    worker: Callable[[str, Path], list[str]],
    echo: Callable[[str], None] = print,
    poll_s: float = 0.2,
) -> float:
    """Runs ``todo`` (a sub-list of the plan ``stages``, in plan order) up to ``jobs`` at a time and
    records each in ``state``; returns the summed stage seconds of this run. A failed stage stops
    new starts; the running ones finish and are recorded, then the failure is raised with the end
    of its log."""
    needs = stage_order(stages)
    complete = {k for k, v in state.get("stages", {}).items() if v.get("complete")} - {s.key for s in todo}
    number = {s.key: i + 1 for i, s in enumerate(stages)}
    (root / LOG_DIR).mkdir(parents=True, exist_ok=True)
    pending, running = list(todo), []
    failed, threads_of = None, _threads(stages, needs, _cores(), jobs)
    hook = _die_with_parent_hook()
    t_stages, cost_done, t_start = 0.0, 0.0, time.time()
    try:
        while pending or running:
            ready = [s for s in pending if all(k in complete for k in needs[s.key])] if failed is None else []
            while ready and len(running) < jobs:
                st = ready.pop(0)
                pending.remove(st)
                threads = threads_of[st.key]
                running.append(_launch(root, st, worker, threads, hook))
                log = running[-1].log.relative_to(root)
                echo(
                    f"[{number[st.key]}/{len(stages)}] {st.title}: started "
                    f"({threads} thread{'s' if threads > 1 else ''}; log {log})"
                )
            if not running:
                if pending and failed is None:
                    raise AQFError(f"internal error: stages {[s.key for s in pending]} wait on stages never run")
                break
            time.sleep(poll_s)
            for r in [r for r in running if r.proc.poll() is not None]:
                running.remove(r)
                r.log_file.close()
                dt = time.time() - r.t0
                if r.proc.returncode != 0 or not r.summary.is_file():
                    if failed is None:
                        failed = (r, r.proc.returncode)
                    continue
                summary = read_json(r.summary, "rerun the study: the stage will run again")
                r.summary.unlink()
                record_stage(root, state, r.stage, dt, summary)
                complete.add(r.stage.key)
                t_stages += dt
                cost_done += r.stage.cost
                left = pending + [x.stage for x in running]
                speed = (time.time() - t_start) / cost_done if cost_done else 1.0
                eta = sum(s.cost for s in left) * speed
                echo(
                    f"[{number[r.stage.key]}/{len(stages)}] {r.stage.title}: done in {fmt_seconds(dt)} "
                    f"(elapsed {fmt_seconds(time.time() - t_start)}, ETA {fmt_seconds(eta)})"
                )
    finally:
        for r in running:  # an exception here (Ctrl-C): the workers stop with this process
            r.proc.terminate()
        for r in running:
            try:
                r.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                r.proc.kill()
            r.log_file.close()
    if failed is not None:
        r, rc = failed
        why = f"exit code {rc}" if rc else "no summary written"
        raise AQFError(
            f"stage '{r.stage.key}' failed ({why}); its log: {r.log}\n{_tail(r.log)}\n"
            "the stages completed so far are kept: rerun the same command to resume"
        )
    return t_stages


def _launch(root: Path, stage: Stage, worker, threads: int, preexec) -> _Running:
    name = stage_log_name(stage.key)
    log, summary = root / LOG_DIR / f"{name}.log", root / LOG_DIR / f"{name}.summary.json"
    summary.unlink(missing_ok=True)  # a summary left by a worker of a killed run is not this run's
    log_file = open(log, "a")  # earlier attempts' logs are kept above this one
    log_file.write(f"\n===== {time.strftime('%Y-%m-%d %H:%M:%S')} {stage.key} ({threads} threads)\n")
    log_file.flush()
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    proc = subprocess.Popen(
        worker(stage.key, summary),
        stdout=log_file,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        preexec_fn=preexec,
    )
    return _Running(stage, proc, log, summary, log_file)


__all__ = ["run_in_lanes", "stage_log_name", "LOG_DIR"]
