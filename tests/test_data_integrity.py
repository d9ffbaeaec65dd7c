"""Data that cannot rot silently: checksums verified on load, actions range-checked, images decoded
by `aqf data verify`, shards checked on resume, one writer per output folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from aqf.cli import main
from aqf.config import load_config
from aqf.data import store
from aqf.data.generate import generate_split
from aqf.data.integrity import DataIntegrityError, check_actions, check_images, writer_lock
from small import SMALL_DATA


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("integrity") / "train"
    generate_split("train", 2, out, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    return out


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_a_fresh_dataset_records_checksums_and_verifies(dataset, capsys):
    m = json.loads((dataset / store.MANIFEST).read_text())
    assert m["checksums"] and all(len(v) == 64 for v in m["checksums"].values())
    assert main(["data", "verify", str(dataset), "--no-progress"]) == 0
    assert "OK" in capsys.readouterr().out


def test_a_changed_data_file_is_refused_by_every_loader(dataset, tmp_path, capsys):
    d = _copy(dataset, tmp_path / "d")
    arrow = sorted(d.glob("data-*.arrow"))[0]
    raw = bytearray(arrow.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # one flipped byte, somewhere inside an image
    arrow.write_bytes(bytes(raw))
    with pytest.raises(DataIntegrityError, match=f"'{arrow.name}' does not match its recorded checksum"):
        store.load_dataset_dir(d)
    for argv in (
        ["data", "verify", str(d)],
        ["data", "inspect", str(d)],
        ["train", "policy", "--data", str(d), "--out", str(tmp_path / "run"), "--steps", "1"],
    ):
        assert main(argv) == 2
        assert "does not match its recorded checksum" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def _resaved(dataset, tmp_path, edit) -> Path:
    """The dataset with ``edit`` applied to its rows, saved as a folder with no recorded checksums
    (what a dataset written before checksums, or by another tool, looks like)."""
    table, _ = store.load_dataset_dir(dataset)
    d = tmp_path / "edited"
    table.map(edit, with_indices=True, features=table.features).save_to_disk(str(d))
    m = json.loads((dataset / store.MANIFEST).read_text())
    m.pop("checksums")
    m["rows"] = len(table)
    (d / store.MANIFEST).write_text(json.dumps(m))
    return d


def test_actions_beyond_the_bound_are_refused_naming_the_row(dataset, tmp_path, capsys):
    def blow_up(row, i):
        if i == 3:
            row["actions"] = (np.asarray(row["actions"]) * 0 + 1e30).tolist()
        return row

    d = _resaved(dataset, tmp_path, blow_up)
    with pytest.raises(DataIntegrityError, match=r"row 3 \(episode .*\) has actions outside \[-10, 10\]"):
        store.load_dataset_dir(d)
    assert main(["data", "verify", str(d)]) == 2 and "row 3" in capsys.readouterr().err
    table, _ = store.load_dataset_dir(dataset)
    check_actions(table, "ok", 10.0)  # the real data are within the bound
    with pytest.raises(DataIntegrityError, match="outside"):
        check_actions(table, "tight", 1e-6)


def test_undecodable_images_are_found_by_verify_naming_the_row(dataset, tmp_path, capsys):
    from datasets import Image as ImageFeature

    table, _ = store.load_dataset_dir(dataset)
    raw = table.cast_column("image", ImageFeature(decode=False))

    def garble(row, i):
        if i in (2, 5):
            row["image"] = {"bytes": b"\x89PNG\r\n\x1a\n garbage", "path": None}
        return row

    bad = raw.map(garble, with_indices=True, features=raw.features)
    with pytest.raises(DataIntegrityError, match=r"row 2 \(episode .*\) has an image that cannot be decoded"):
        check_images(bad, "dataset 'x'")
    d = tmp_path / "garbled"
    bad.cast_column("image", ImageFeature()).save_to_disk(str(d))
    m = json.loads((dataset / store.MANIFEST).read_text())
    m.pop("checksums")
    (d / store.MANIFEST).write_text(json.dumps(m))
    assert main(["data", "verify", str(d), "--no-progress"]) == 2
    assert "row 2" in capsys.readouterr().err
    # loading decodes every frame, with or without checksums (they vouch for the bytes, not for the writer)
    with pytest.raises(DataIntegrityError, match=r"row 2 \(episode .*\) has an image that cannot be decoded"):
        store.load_dataset_dir(d)
    from aqf.data.integrity import file_checksums

    m["checksums"] = file_checksums(d)
    (d / store.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(DataIntegrityError, match=r"row 2 \(episode .*\) has an image that cannot be decoded"):
        store.load_dataset_dir(d)
    assert main(["train", "policy", "--data", str(d), "--out", str(tmp_path / "run"), "--steps", "1"]) == 2
    assert "cannot be decoded" in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_one_writer_per_folder(dataset, tmp_path):
    out = tmp_path / "busy"
    with writer_lock(out):
        with pytest.raises(DataIntegrityError, match="is being written by another process"):
            with writer_lock(out):
                pass
        with pytest.raises(DataIntegrityError, match="is being written by another process"):
            generate_split("train", 1, out, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    generate_split("train", 1, out, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)  # free now
    assert store.load_dataset_dir(out)[0].num_rows > 0


def test_a_corrupted_shard_is_caught_on_resume(tmp_path):
    out = tmp_path / "shards"
    rows = {k: [] for k in store.features(8)}
    table, _ = store.load_dataset_dir(_generated_small(tmp_path))
    for k in rows:
        rows[k] = table[k][:3]
    store.write_shard(out, 0, rows, 8, {"episodes": ["e"]})
    assert store.finished_shard(out, 0, 8).num_rows == 3
    arrow = sorted(store.shard_dir(out, 0).glob("data-*.arrow"))[0]
    raw = bytearray(arrow.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    arrow.write_bytes(bytes(raw))
    with pytest.raises(store.DatasetFileError, match="recorded checksum.*delete .* to regenerate that shard"):
        store.finished_shard(out, 0, 8)


def _generated_small(tmp_path):
    d = tmp_path / "src"
    generate_split("train", 1, d, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    return d
