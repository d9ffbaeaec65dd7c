"""``RunFolder``, the one resumable-folder guard behind data generation, both trainers, evaluation and
``aqf reproduce``: same job -> its record, another job -> refused naming the keys, foreign folder ->
refused, nothing touched by a refusal."""

import json

import pytest

from aqf.errors import AQFError
from aqf.run_folder import RunFolder, config_differences


def _folder(root):
    return RunFolder(root, "run.json", "a run with a different config", "choose a new --out")


def test_new_same_other_and_foreign_folders(tmp_path):
    f = _folder(tmp_path / "run")
    rec = {"config": {"lr": 1e-3, "steps": 10}}
    assert f.check(rec) is None and not f.root.exists()  # checking writes nothing
    f.write(rec)
    assert f.check(rec) == rec
    with pytest.raises(AQFError, match=r"holds a run with a different config \(config.lr: 0.001 -> 0.002\); choose"):
        f.check({"config": {"lr": 2e-3, "steps": 10}})
    assert json.loads(f.record_path.read_text()) == rec  # a refusal touches nothing
    ignore_steps = lambda a, b: [d for d in config_differences(a, b) if "steps" not in d]
    assert f.check({"config": {"lr": 1e-3, "steps": 20}}, ignore_steps) == rec
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(AQFError, match="is not empty and holds no run.json; choose an empty or new --out"):
        _folder(foreign).check(rec)
    assert _folder(foreign).check(rec, foreign_ok=None) is None
    (tmp_path / "file").write_text("x")
    with pytest.raises(AQFError, match="exists and is not a directory"):
        _folder(tmp_path / "file").check(rec)
    f.record_path.write_text("{cut")
    with pytest.raises(AQFError, match="is unreadable"):
        f.check(rec)


def test_a_validator_refuses_a_record_this_tool_did_not_write(tmp_path):
    from aqf.data import store

    d = tmp_path / "data"
    d.mkdir()
    (d / store.MANIFEST).write_text(json.dumps({"format": "someone-elses", "identity": {"split": "train"}}))
    with pytest.raises(store.DatasetFileError, match="is not an aqf-objectnav-samples manifest"):
        store.prepare_output(d, {"split": "train"})  # read once, checked once
    (d / store.MANIFEST).write_text(json.dumps({"format": store.FORMAT, "identity": {"split": "train"}}))
    assert store.prepare_output(d, {"split": "train"})["identity"] == {"split": "train"}


def test_move_aside_keeps_the_old_folder(tmp_path):
    f = _folder(tmp_path / "study")
    f.write({"a": 1})
    aside = f.move_aside()
    assert aside.name.startswith("study.replaced-") and json.loads((aside / "run.json").read_text()) == {"a": 1}
    assert not f.root.exists()


def test_backbone_runs_now_remember_their_config(tmp_path):
    from aqf.config import load_config
    from aqf.data.generate import generate_split
    from aqf.train.pretrain_backbone import pretrain_backbone
    from small import SMALL_DATA, VL_FROM_SCRATCH

    data = tmp_path / "data"
    generate_split("train", 2, data, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    sets = SMALL_DATA + VL_FROM_SCRATCH + ["train.backbone.eval_rows=2", "backbone.max_pixels=3136"]
    pretrain_backbone(data, tmp_path / "bb", load_config("tiny", sets), steps=1)
    assert json.loads((tmp_path / "bb" / "run.json").read_text())["config"]["train"]["backbone"]["lr"] > 0
    with pytest.raises(AQFError, match=r"a backbone run with a different config or data \(config.train.backbone.lr"):
        pretrain_backbone(data, tmp_path / "bb", load_config("tiny", sets + ["train.backbone.lr=1e-2"]), steps=1)
    pretrain_backbone(data, tmp_path / "bb", load_config("tiny", sets), steps=2)  # a longer run continues it


def test_a_field_added_since_the_record_at_its_default_is_no_difference():
    """Records written before a config field existed still match while the new field keeps its
    default; a non-default value, a changed value and a removed field are still differences."""
    defaults = {"backbone": {"layer": -1, "runner": "auto"}, "train": {"compile": False}}
    old = {"backbone": {"layer": 0}}
    assert (
        config_differences(
            old, {"backbone": {"layer": 0, "runner": "auto"}, "train": {"compile": False}}, defaults=defaults
        )
        == []
    )
    assert config_differences(old, {"backbone": {"layer": 0, "runner": "tower"}}, defaults=defaults) == [
        "backbone.runner: None -> 'tower'"
    ]
    assert config_differences(old, {"backbone": {"layer": 1, "runner": "auto"}}, defaults=defaults) == [
        "backbone.layer: 0 -> 1"
    ]
    assert config_differences({"backbone": {"layer": 0, "gone": 1}}, {"backbone": {"layer": 0}}, defaults=defaults) == [
        "backbone.gone: 1 -> None"
    ]
    # without defaults every added key is a difference (the old behaviour, for callers that want it)
    assert config_differences(old, {"backbone": {"layer": 0, "runner": "auto"}}) == ["backbone.runner: None -> 'auto'"]


def test_a_training_run_recorded_before_a_new_field_still_resumes():
    from aqf.config import load_config, to_dict
    from aqf.train.hf import run_differences

    new = {"config": to_dict(load_config("tiny")), "data": {"episodes": 4}}
    old = json.loads(json.dumps(new))
    del old["config"]["backbone"]["vision_runner"]
    assert run_differences(old, new) == []
    changed = json.loads(json.dumps(new))
    changed["config"]["backbone"]["hidden_layer"] = 3
    assert run_differences(old, changed) == ["config.backbone.hidden_layer: 0 -> 3"]
    # settings that change only speed may differ (aqf.typed_config.SPEED_ONLY_KEYS); the data may not
    faster = json.loads(json.dumps(new))
    faster["config"]["backbone"]["vision_runner"] = "tower"
    faster["config"]["train"]["policy"]["compile"] = True
    faster["config"]["train"]["policy"]["encode_cache_mb"] = 0
    assert run_differences(old, faster) == []
    assert run_differences(old, {**new, "data": {"episodes": 5}}) == ["data.episodes: 4 -> 5"]
