"""``aqf data export-lerobot``: the LeRobotDataset v3.0 layout (written down here from LeRobot 0.4.4's
own writer), the content round trip (frames, actions, chunks, tasks, chunks rebuilt from future
states), refusal of a non-empty output, an interrupted export, and (``slow``) loading in LeRobot
itself in a throwaway venv (``lerobot`` pins torch < 2.11, so it cannot share this venv)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import venv
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from aqf.config import load_config
from aqf.data.generate import generate_split
from aqf.data.lerobot_export import IMAGE_KEY, episode_order, export_lerobot
from aqf.data.store import load_dataset_dir
from aqf.errors import AQFError
from small import SMALL_DATA

HERE = Path(__file__).parent
LEROBOT = "lerobot==0.4.4"
# LeRobot v3.0: what LeRobotDataset.create(...).finalize() writes for image features (no video)
INFO_KEYS = {
    "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features",
}  # fmt: skip
DEFAULT_FEATURES = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
EPISODE_COLUMNS = {
    "episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
    "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index",
}  # fmt: skip
STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def _make(root: Path, every: float) -> tuple[Path, Path]:
    src, out = root / f"src{every}", root / f"lerobot{every}"
    cfg = load_config(
        "tiny", SMALL_DATA + [f"data.sampling.sample_every_s={every}", "data.dataset.max_template_share=1.0"]
    )
    generate_split("train", 3, src, cfg, workers=1, show_progress=False)
    export_lerobot(src, out)
    return src, out


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return _make(tmp_path_factory.mktemp("lerobot"), 0.5)


def _to_local(o, p):
    c, s = np.cos(o[2]), np.sin(o[2])
    d = p[:2] - o[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], np.cos(p[2] - o[2]), np.sin(p[2] - o[2])])


def _expected(src: Path, every: float) -> dict:
    t, _ = load_dataset_dir(src)
    eps = episode_order(t["episode_id"], t["sample_kind"], t["time_s"], every)
    rows = [t[i] for e in eps for i in e]
    return {
        "images": np.stack([np.asarray(r["image"].convert("RGB")) for r in rows]),
        "actions": np.stack([np.asarray(r["actions"], np.float32) for r in rows]),
        "poses": np.stack([np.asarray(r["pose"]) for r in rows]),
        "expert": np.array([r["sample_kind"] == "expert" for r in rows]),
        "episode": np.array([k for k, e in enumerate(eps) for _ in e]),
        "task": [r["task"] for r in rows],
    }


def test_layout_is_lerobot_v3(exported):
    src, out = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert set(info) == INFO_KEYS and info["codebase_version"] == "v3.0" and info["video_path"] is None
    assert info["fps"] == 2 and info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    f = info["features"]
    assert DEFAULT_FEATURES <= set(f)
    assert f[IMAGE_KEY] == {"dtype": "image", "shape": [56, 56, 3], "names": ["height", "width", "channels"]}
    assert f["observation.state"]["shape"] == [3] and f["action"]["shape"] == [4]
    assert f["action_chunk"]["shape"] == [8, 4] and f["instruction"]["dtype"] == "string"
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert set(data.column_names) == set(f)  # task text lives in tasks.parquet, by task_index
    assert str(data.schema.field(IMAGE_KEY).type) == "struct<bytes: binary, path: string>"
    assert str(data.schema.field("observation.state").type) == "fixed_size_list<element: float>[3]"
    assert b"huggingface" in data.schema.metadata  # the datasets features LeRobot reads back
    n = data.num_rows
    assert info["total_frames"] == n and info["splits"] == {"train": f"0:{info['total_episodes']}"}
    d = data.select(["index", "frame_index", "episode_index", "timestamp"]).to_pydict()
    assert d["index"] == list(range(n))
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert len(eps) == info["total_episodes"] and EPISODE_COLUMNS <= set(eps[0])
    pos = 0
    for e in eps:  # contiguous frame ranges, frame_index restarting at 0, timestamps on the fps grid
        assert e["dataset_from_index"] == pos and e["length"] == e["dataset_to_index"] - pos
        for j in range(pos, e["dataset_to_index"]):
            assert d["episode_index"][j] == e["episode_index"] and d["frame_index"][j] == j - pos
            assert d["timestamp"][j] == pytest.approx((j - pos) / info["fps"])
        assert np.asarray(e[f"stats/{IMAGE_KEY}/mean"]).shape == (3, 1, 1)
        pos = e["dataset_to_index"]
    assert pos == n
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pandas()
    assert list(tasks.columns) == ["task_index"] and len(tasks) == info["total_tasks"]
    assert sorted(tasks["task_index"]) == list(range(len(tasks)))
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(f) - {k for k, v in f.items() if v["dtype"] == "string"}
    assert all(set(s) == STATS for s in stats.values())
    assert np.asarray(stats[IMAGE_KEY]["mean"]).shape == (3, 1, 1) and stats["action"]["count"] == [n]
    assert 0.0 <= np.min(stats[IMAGE_KEY]["min"]) <= np.max(stats[IMAGE_KEY]["max"]) <= 1.0


def test_frames_actions_chunks_and_tasks_round_trip(exported):
    src, out = exported
    exp = _expected(src, 0.5)
    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pylist()
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pandas()
    task_of = {int(i): t for t, i in zip(tasks.index, tasks["task_index"])}
    assert len(data) == len(exp["images"])
    for i, r in enumerate(data):
        img = np.asarray(Image.open(io.BytesIO(r[IMAGE_KEY]["bytes"])).convert("RGB"))
        assert np.array_equal(img, exp["images"][i])
        assert np.allclose(r["action"], exp["actions"][i][0]) and np.allclose(r["action_chunk"], exp["actions"][i])
        assert np.allclose(r["observation.state"], exp["poses"][i], atol=1e-5)
        assert task_of[r["task_index"]] == exp["task"][i]
    # within an expert episode the state k frames ahead, in the current frame, is the chunk's step k
    rebuilt = 0
    for i, r in enumerate(data):
        if not exp["expert"][i]:
            continue
        for k in range(1, 9):
            j = i + k
            if j >= len(data) or exp["episode"][j] != exp["episode"][i]:
                break
            got = _to_local(np.asarray(r["observation.state"], float), np.asarray(data[j]["observation.state"], float))
            assert np.allclose(got, exp["actions"][i][k - 1], atol=1e-4)
            rebuilt += 1
    assert rebuilt >= 40
    kinds = [r["sample_kind"] for r in data]
    lengths = np.bincount(exp["episode"])
    assert all(lengths[exp["episode"][i]] == 1 for i, k in enumerate(kinds) if k == "recovery")


def test_export_refuses_a_non_empty_folder_and_an_interrupted_one_keeps_it(exported, tmp_path, monkeypatch):
    src, out = exported
    with pytest.raises(AQFError, match="not empty; pass --force"):
        export_lerobot(src, out)
    target = tmp_path / "keep"
    target.mkdir()
    (target / "mine.txt").write_text("precious")
    import aqf.data.lerobot_export as mod

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(mod, "atomic_write_json", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        export_lerobot(src, target, force=True)
    assert (target / "mine.txt").read_text() == "precious" and sorted(p.name for p in tmp_path.iterdir()) == ["keep"]
    monkeypatch.undo()
    export_lerobot(src, target, force=True)
    assert not (target / "mine.txt").exists() and (target / "meta/info.json").is_file()
    with pytest.raises(AQFError, match="does not exist"):
        export_lerobot(tmp_path / "nothing", tmp_path / "o")
    with pytest.raises(AQFError, match="non-integer frame rate"):
        from aqf.data.lerobot_export import dataset_fps

        dataset_fps({"identity": {"labeling": {"sampling": {"sample_every_s": 0.3}}}}, None)


@pytest.mark.slow
def test_lerobot_itself_loads_the_export_and_rebuilds_the_chunk(tmp_path):
    """LeRobot 0.4.4 from the registry in a throwaway venv (several GB: it brings its own torch);
    ``AQF_LEROBOT_PYTHON`` names the interpreter of an existing one instead."""
    py = os.environ.get("AQF_LEROBOT_PYTHON")
    if not py:
        env_dir = tmp_path / "lerobot-venv"
        venv.EnvBuilder(with_pip=True).create(env_dir)
        py = str(env_dir / "bin" / "python")
        subprocess.run([py, "-m", "pip", "install", "-q", LEROBOT], check=True)
    for every in (0.5, 1.0):
        src, out = _make(tmp_path, every)
        exp = _expected(src, every)
        npz = tmp_path / f"expected{every}.npz"
        np.savez(npz, **{k: v for k, v in exp.items() if k != "task"})
        res = subprocess.run(
            [str(py), str(HERE / "lerobot_check.py"), str(out), str(npz), "0.5"],
            capture_output=True,
            text=True,
            env={"HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"},
        )
        assert res.returncode == 0, res.stderr[-3000:]
        got = json.loads(res.stdout.strip().splitlines()[-1])
        assert got["frames"] == len(exp["images"]) and got["rebuilt_chunks"] > 0 and got["max_error_m"] < 1e-4
        assert got["chunk_steps_per_frame"] == (1 if every == 0.5 else 2)
