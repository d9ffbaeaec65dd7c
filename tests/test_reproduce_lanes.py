"""``aqf reproduce --jobs N``'s stage runner (aqf.reproduce.lanes) with stand-in worker processes:
independent stages overlap, a stage waits for the stages it needs, threads follow from the plan, a
failure stops new starts and shows its log, a rerun resumes, workers die with their parent."""

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import aqf.reproduce.lanes as lanes
from aqf.errors import AQFError
from aqf.reproduce.stage_state import stage_order
from aqf.reproduce.stages import Stage, read_state, run_stages

# a stand-in stage: logs its start and end (wall clock), sleeps, writes its summary; FAIL_KEYS fail
WORKER = textwrap.dedent(
    """
    import json, os, sys, time
    key, summary, events, sleep = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    name = key.replace("/", "__")
    with open(os.path.join(events, name + ".start"), "w") as f:
        f.write(repr(time.time()))
    print("working on", key, flush=True)
    time.sleep(sleep)
    if key in os.environ.get("FAIL_KEYS", "").split(","):
        print("boom-marker: the stage broke", flush=True)
        sys.exit(3)
    with open(os.path.join(events, name + ".end"), "w") as f:
        f.write(repr(time.time()))
    json.dump({"key": key, "threads": int(os.environ["OMP_NUM_THREADS"])}, open(summary, "w"))
    """
)


def _worker(events: Path, sleep: float = 0.4):
    events.mkdir(parents=True, exist_ok=True)
    return lambda key, summary: [sys.executable, "-c", WORKER, key, str(summary), str(events), str(sleep)]


def _noop():
    raise AssertionError("a --jobs run never runs a stage in its own process")


def _times(events: Path, key: str) -> tuple[float, float]:
    name = key.replace("/", "__")
    return float((events / f"{name}.start").read_text()), float((events / f"{name}.end").read_text())


@pytest.fixture
def four_cores(monkeypatch):
    monkeypatch.setattr(lanes, "_cores", lambda: 4)


def test_independent_stages_overlap_and_a_stage_waits_for_what_it_needs(tmp_path, four_cores):
    stages = [
        Stage("data/a", "A", _noop, needs=()),
        Stage("data/b", "B", _noop, needs=()),
        Stage("train/c", "C", _noop, needs=("data/a",)),
        Stage("train/e", "E", _noop, needs=("data/a",)),
        Stage("report", "R", _noop),  # needs=None: every stage before it
    ]
    lines = []
    state = run_stages(tmp_path, stages, echo=lines.append, jobs=2, worker=_worker(tmp_path / "ev"))
    ev = tmp_path / "ev"
    (a0, a1), (b0, b1) = _times(ev, "data/a"), _times(ev, "data/b")
    assert a0 < b1 and b0 < a1  # side by side
    assert _times(ev, "train/c")[0] >= a1 and _times(ev, "train/e")[0] >= a1
    assert _times(ev, "report")[0] >= max(_times(ev, k)[1] for k in ("data/b", "train/c", "train/e"))
    done = read_state(tmp_path)["stages"]
    assert list(done) == list(state["stages"]) and all(v["complete"] for v in done.values()) and len(done) == 5
    # cores // jobs threads where another stage can run beside it, every core for the report
    threads = {k: v["summary"]["threads"] for k, v in done.items()}
    assert threads == {"data/a": 2, "data/b": 2, "train/c": 2, "train/e": 2, "report": 4}
    assert "[3/5] C: started (2 threads; log logs/stages/train__c.log)" in lines
    assert "working on train/c" in (tmp_path / "logs" / "stages" / "train__c.log").read_text()
    assert not list((tmp_path / "logs" / "stages").glob("*.summary.json"))  # recorded, then removed
    assert "5 stages complete" in lines[-1] and "up to 2 at once" in lines[-1]
    # the run's wall time and the summed stage time are both named (stages side by side sum to more)
    m = re.search(r"\((\d+):(\d\d) in this run; (\d+):(\d\d) of stage time", lines[-1])
    wall, summed = int(m[1]) * 60 + int(m[2]), int(m[3]) * 60 + int(m[4])
    assert abs(summed - sum(v["seconds"] for v in done.values())) <= 1
    assert abs(wall - read_state(tmp_path)["runs"][-1]["seconds"]) <= 1


def test_after_orders_stages_under_jobs_and_takes_the_whole_core_when_nothing_can_run_beside(tmp_path, four_cores):
    """``after``: a stage waits for one it does not read (only where that one is part of the run),
    and the thread plan counts the order: nothing can run beside the waiting stage."""
    from aqf.reproduce.stage_state import stages_until

    stages = [
        Stage("data/a", "A", _noop, needs=()),
        Stage("extra", "X", _noop, needs=()),
        Stage("model", "M", _noop, needs=("data/a",), after=("extra",)),
        Stage("train", "T", _noop, needs=("model",)),
    ]
    assert stage_order(stages)["model"] == ("data/a", "extra")
    assert [s.key for s in stages_until(stages, "model")] == ["data/a", "model"]  # not read: not kept
    assert stage_order(stages_until(stages, "model"))["model"] == ("data/a",)
    ev = tmp_path / "ev"
    run_stages(tmp_path, stages, echo=lambda s: None, jobs=2, worker=_worker(ev, sleep=0.3))
    assert _times(ev, "model")[0] >= max(_times(ev, "extra")[1], _times(ev, "data/a")[1])
    threads = {k: v["summary"]["threads"] for k, v in read_state(tmp_path)["stages"].items()}
    assert threads == {"data/a": 2, "extra": 2, "model": 4, "train": 4}


def test_a_failed_stage_stops_new_starts_keeps_the_finished_ones_and_a_rerun_resumes(tmp_path, four_cores, monkeypatch):
    stages = [
        Stage("a", "A", _noop, needs=()),
        Stage("b", "B", _noop, needs=()),
        Stage("c", "C", _noop, needs=("a",)),
        Stage("d", "D", _noop, needs=("c",)),
    ]
    ev = tmp_path / "ev"
    monkeypatch.setenv("FAIL_KEYS", "a")
    with pytest.raises(AQFError) as err:
        run_stages(tmp_path, stages, echo=lambda s: None, jobs=2, worker=_worker(ev, sleep=0.3))
    msg = str(err.value)
    assert "stage 'a' failed (exit code 3)" in msg and "boom-marker: the stage broke" in msg
    assert "logs/stages/a.log" in msg and "rerun the same command to resume" in msg
    assert list(read_state(tmp_path)["stages"]) == ["b"]  # b ran beside a and finished; c never began
    assert not (ev / "c.start").exists()
    monkeypatch.setenv("FAIL_KEYS", "")
    lines = []
    run_stages(tmp_path, stages, echo=lines.append, jobs=2, worker=_worker(ev, sleep=0.1))
    assert "1 of 4 stages are complete" in lines[0] and set(read_state(tmp_path)["stages"]) == set("abcd")
    log = (tmp_path / "logs" / "stages" / "a.log").read_text()
    assert log.count("===== ") == 2 and "boom-marker" in log  # the failed attempt's log is kept


def test_threads_follow_from_the_plan(tmp_path):
    """On the tiny study's plan with 4 cores and --jobs 2: the stages nothing can run beside keep
    every core; phase 1 beside the data splits and the policies' stages share."""
    from aqf.reproduce.pipeline import Study, plan

    stages = plan(Study.create("tiny", tmp_path / "s"))
    threads = lanes._threads(stages, stage_order(stages), cores=4, jobs=2)
    assert threads["vision"] == 2 == threads["data/train"] == threads["baselines"] and threads["backbone"] == 4
    assert (
        threads["train/seed0/direct_fusion-full_update"] == 2 == threads["closed_loop/seed0/action_qformer-full_update"]
    )
    # the comparison and the analysis can run beside the action-pressure sweep's cells; the report cannot
    assert threads["compare/seed0"] == threads["analysis/seed0"] == 2 == threads["sweep/seed0/direct_fusion/reference"]
    assert threads["report"] == 4
    no_sweep = plan(Study.create("tiny", tmp_path / "t", ["reproduce.sweep.enabled=false"]))
    alone = lanes._threads(no_sweep, stage_order(no_sweep), cores=4, jobs=2)
    assert alone["compare/seed0"] == alone["analysis/seed0"] == alone["report"] == 4
    assert lanes._threads(stages, stage_order(stages), cores=1, jobs=2)["train/seed0/direct_fusion-full_update"] == 1


def test_a_stage_that_needs_one_planned_after_it_is_an_internal_error(tmp_path):
    stages = [Stage("a", "A", _noop, needs=("b",)), Stage("b", "B", _noop, needs=())]
    with pytest.raises(AQFError, match="needs \\['b'\\], which are not planned before it"):
        run_stages(tmp_path, stages, echo=lambda s: None, jobs=2, worker=_worker(tmp_path / "ev"))
    with pytest.raises(AQFError, match="needs a worker"):
        run_stages(tmp_path, [Stage("b", "B", _noop)], echo=lambda s: None, jobs=2)


PARENT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from aqf.reproduce.stages import Stage, run_stages
    root, pids = Path(sys.argv[1]), Path(sys.argv[2])
    code = "import os, sys, time; open(sys.argv[1], 'w').write(str(os.getpid())); time.sleep(60)"
    worker = lambda key, summary: [sys.executable, "-c", code, str(pids / key)]
    run_stages(root, [Stage("x", "X", None, needs=()), Stage("y", "Y", None, needs=())], jobs=2, worker=worker)
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_die_with_a_killed_parent(tmp_path):
    """A study killed with SIGKILL leaves no worker running: a restart never runs beside an orphan."""
    pids = tmp_path / "pids"
    pids.mkdir()
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path / "study"), str(pids)], env=env)
    deadline = time.time() + 60
    while len(list(pids.iterdir())) < 2 and time.time() < deadline:
        time.sleep(0.1)
    workers = [int(p.read_text()) for p in pids.iterdir()]
    assert len(workers) == 2
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=30)
    deadline = time.time() + 20
    alive = workers
    while alive and time.time() < deadline:
        alive = [w for w in alive if _alive(w)]
        time.sleep(0.1)
    assert alive == []
    assert not (tmp_path / "study" / "stages.json").exists()  # nothing recorded for the killed stages


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


def test_a_stage_summary_left_by_a_killed_run_is_not_taken_for_this_run(tmp_path, four_cores):
    logs = tmp_path / "logs" / "stages"
    logs.mkdir(parents=True)
    (logs / "a.summary.json").write_text(json.dumps({"stale": True}))
    run_stages(
        tmp_path, [Stage("a", "A", _noop, needs=())], echo=lambda s: None, jobs=2, worker=_worker(tmp_path / "e")
    )
    assert read_state(tmp_path)["stages"]["a"]["summary"] == {"key": "a", "threads": 4}
