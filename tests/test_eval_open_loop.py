"""``aqf eval open-loop``: a policy folder scored on every row of a dataset split equals the training
run's open-loop report at the same rows and seed, the baselines and intervals are the rows' own,
a re-run returns the report untouched, and bad input is refused with a message naming it."""

import json

import numpy as np
import pytest

from aqf.cli import main
from aqf.config import load_config
from aqf.data.generate import generate_split
from aqf.data.provenance import load_labeled_dataset
from aqf.data.semantics import trajectory_direction
from aqf.eval.evaluate import load_for_eval
from aqf.eval.open_loop import evaluate_open_loop, majority_direction, mean_chunk
from aqf.model.sequence import SequenceBuilder
from small import SMALL_DATA, save_small_policy


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("open_loop")
    data = root / "data" / "val"
    generate_split("val", 3, data, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    return save_small_policy(root / "run" / "policy", []), data


def _args(ckpt, data, out, *extra):
    return ["eval", "open-loop", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(out), "--no-progress"] + [
        str(x) for x in extra
    ]


def test_every_row_is_scored_like_the_training_runs_report_with_its_baselines(setup, tmp_path, capsys):
    ckpt, data = setup
    out = tmp_path / "ev"
    assert main(_args(ckpt, data, out, "--train-data", data)) == 0
    printed = capsys.readouterr().out
    assert "| direction agreement |" in printed and "report in" in printed
    path = out / f"open_loop-{data.name}.json"
    rep = json.loads(path.read_text())
    ol = rep["open_loop"]

    lp, cfg = load_for_eval(str(ckpt), None, [])
    table, _ = load_labeled_dataset(data, cfg.data)
    assert rep["identity"]["rows"] == len(table) and rep["identity"]["data"] == str(data.resolve())
    direct = evaluate_open_loop(
        lp.model,
        SequenceBuilder(lp.model.processor, cfg.backbone),
        table,
        len(table),
        cfg.seed,
        mean_chunk(table),
        majority=majority_direction(table),
    )
    for key in ("rows_with_motion", "direction_agreement", "ade_m", "majority_direction_baseline_agreement"):
        assert ol[key] == pytest.approx(direct[key]), key

    # the baseline and its interval, counted here from the rows themselves
    a, m = np.asarray(table["actions"]), np.asarray(table["mask"], dtype=bool)
    dirs = [trajectory_direction(a[i], m[i]) for i in range(len(a)) if m[i].any()]
    assert ol["rows_with_motion"] == len(dirs)
    base = ol["majority_direction_baseline_interval"]
    assert base["n"] == len(dirs) and base["k"] == sum(d == ol["majority_direction"] for d in dirs)
    iv = ol["direction_agreement_interval"]
    assert iv["k"] / iv["n"] == pytest.approx(ol["direction_agreement"]) and iv["lo"] <= iv["rate"] <= iv["hi"]
    # rows of one episode are one unit: the interval is over the source episodes
    episodes = {table[i]["episode_id"] for i in range(len(table)) if m[i].any()}
    assert iv["unit"] == "episodes" and iv["units"] == len(episodes)
    assert sum(c[1] for c in ol["direction_agreement_clusters"]) == ol["rows_with_motion"]
    assert (out / f"open_loop-{data.name}.md").read_text().startswith("# Open loop:")
    # the per-template split covers every row with motion and averages back to the whole
    by = ol["direction_agreement_by_template"]
    assert set(by) <= set(table["template"]) and sum(v["rows"] for v in by.values()) == ol["rows_with_motion"]
    mean = sum(v["rows"] * v["direction_agreement"] for v in by.values()) / ol["rows_with_motion"]
    assert mean == pytest.approx(ol["direction_agreement"])

    # a re-run returns the report as it is; other settings in the same folder are refused
    stamp = path.stat().st_mtime_ns
    assert main(_args(ckpt, data, out, "--train-data", data)) == 0
    assert path.stat().st_mtime_ns == stamp
    capsys.readouterr()
    assert main(_args(ckpt, data, out, "--train-data", data, "--rows", 4)) == 2
    err = capsys.readouterr().err
    assert "other settings (rows differ)" in err and "nothing was changed" in err
    assert path.stat().st_mtime_ns == stamp


def test_bad_input_is_refused_by_name(setup, tmp_path, capsys):
    ckpt, data = setup
    # the small policy's metadata records no training data: the baselines need it named
    assert main(_args(ckpt, data, tmp_path / "a")) == 2
    assert "does not record its training data: pass --train-data" in capsys.readouterr().err
    assert main(_args(ckpt, data, tmp_path / "b", "--train-data", tmp_path / "nowhere")) == 2
    assert "is not there" in capsys.readouterr().err
    assert main(_args(ckpt, tmp_path / "nodata", tmp_path / "c", "--train-data", data)) == 2
    assert "nodata" in capsys.readouterr().err
    assert main(_args(ckpt, data, tmp_path / "d", "--train-data", data, "--rows", -1)) == 2
    assert "rows must be >= 0" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert main(_args(ckpt, data, tmp_path / "file", "--train-data", data)) == 2
    assert "is a file, not an evaluation folder" in capsys.readouterr().err
