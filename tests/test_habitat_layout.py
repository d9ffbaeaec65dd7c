"""HM3D's Habitat layout end to end: ``aqf sim record`` writes content/ files with per-file episode
ids (they collide across scenes) and ``reference_replay`` agent states; ``import-habitat`` keys
recordings by (scene, episode id) and keeps every episode; malformed files name file and episode."""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from aqf.config import load_config
from aqf.data import store
from aqf.data.habitat_import import import_habitat, scene_key
from aqf.data.habitat_record import record_habitat
from aqf.data.lerobot_export import export_lerobot
from aqf.errors import AQFError
from aqf.sim.episodes import from_habitat_position, habitat_quat_to_yaw
from small import SMALL_DATA


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny", SMALL_DATA)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, cfg):
    root = tmp_path_factory.mktemp("hm3d")
    summary = record_habitat(root / "rec", cfg, "objectnav", "train", 6, seed=2, step_dt=0.5)
    return root / "rec", summary


def _content(rec: Path) -> dict[str, dict]:
    return {p.name: json.loads(gzip.decompress(p.read_bytes())) for p in sorted((rec / "content").glob("*.json.gz"))}


def test_episode_ids_collide_across_scenes_and_every_episode_is_imported(recorded, cfg, tmp_path):
    rec, summary = recorded
    content = _content(rec)
    assert (
        summary["scenes"] == len(content) >= 2
        and json.loads(gzip.decompress((rec / "train.json.gz").read_bytes()))["episodes"] == []
    )
    ids = [e["episode_id"] for c in content.values() for e in c["episodes"]]
    assert len(ids) == 6 and len(set(ids)) < len(ids)  # Habitat numbers episodes per file
    assert all(
        "reference_replay" in e and not (rec / "trajectories").joinpath("x").exists()
        for c in content.values()
        for e in c["episodes"]
    )
    n, stats = import_habitat(rec, tmp_path / "ds", cfg, show_progress=False)
    table, _ = store.load_dataset_dir(tmp_path / "ds")
    assert stats["source_episodes"] == 6 and stats["episodes_without_trajectory"] == 0 and n == len(table)
    keys = {f"{scene_key(e['scene_id'])}:{e['episode_id']}" for c in content.values() for e in c["episodes"]}
    assert set(table["episode_id"]) == keys  # every (scene, id) kept, none merged
    # each row's pose is the replay's agent state at the row's recorded step (0.5 s per step)
    replay = {
        f"{scene_key(e['scene_id'])}:{e['episode_id']}": e["reference_replay"]
        for c in content.values()
        for e in c["episodes"]
    }
    for row in table:
        st = replay[row["episode_id"]][row["step"]]["agent_state"]
        x, y = from_habitat_position(st["position"])
        assert row["pose"][:2] == pytest.approx([x, y], abs=1e-6)
        assert np.cos(row["pose"][2] - habitat_quat_to_yaw(st["rotation"])) == pytest.approx(1.0, abs=1e-9)
        assert row["time_s"] == pytest.approx(0.5 * row["step"])
    # the imported dataset exports to LeRobot with the frame rate of its sampling
    assert export_lerobot(tmp_path / "ds", tmp_path / "lr")["fps"] == 1


def test_poses_json_and_replay_give_the_same_rows(recorded, cfg, tmp_path):
    rec, _ = recorded
    with_poses = tmp_path / "rec-poses"
    record_habitat(with_poses, cfg, "objectnav", "train", 6, seed=2, step_dt=0.5, poses_json=True)
    import_habitat(rec, tmp_path / "a", cfg, show_progress=False)
    import_habitat(with_poses, tmp_path / "b", cfg, show_progress=False)
    ta, _ = store.load_dataset_dir(tmp_path / "a")
    tb, _ = store.load_dataset_dir(tmp_path / "b")
    assert ta["episode_id"] == tb["episode_id"] and len(ta) == len(tb)
    # the same motion; labels may differ, since poses.json adds geodesic distances (progress-to-go)
    np.testing.assert_allclose(np.asarray(ta["actions"]), np.asarray(tb["actions"]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(ta["pose"]), np.asarray(tb["pose"]), atol=1e-6)


def _rewrite(rec: Path, dst: Path, edit) -> Path:
    shutil.copytree(rec, dst)
    p = sorted((dst / "content").glob("*.json.gz"))[0]
    data = json.loads(gzip.decompress(p.read_bytes()))
    edit(data)
    p.write_bytes(gzip.compress(json.dumps(data).encode()))
    return p


def test_malformed_sources_name_the_file_and_episode(recorded, cfg, tmp_path):
    rec, _ = recorded

    def no_state(d):
        del d["episodes"][1]["reference_replay"][2]["agent_state"]

    p = _rewrite(rec, tmp_path / "s1", no_state)
    with pytest.raises(
        store.DatasetFileError, match=rf"{p.name}.*episode '1'.*reference_replay step 2 has no agent_state"
    ):
        import_habitat(tmp_path / "s1", tmp_path / "d1", cfg, show_progress=False)

    def nan_state(d):
        d["episodes"][0]["reference_replay"][3]["agent_state"]["position"][0] = float("nan")

    p = _rewrite(rec, tmp_path / "s2", nan_state)
    with pytest.raises(store.DatasetFileError, match=rf"{p.name}.*episode '0'.*'position' has NaN or inf at step 3"):
        import_habitat(tmp_path / "s2", tmp_path / "d2", cfg, show_progress=False)

    def no_scene(d):
        del d["episodes"][0]["scene_id"]

    p = _rewrite(rec, tmp_path / "s3", no_scene)
    with pytest.raises(AQFError, match=rf"episode 0 in '.*{p.name}' is malformed.*scene_id"):
        import_habitat(tmp_path / "s3", tmp_path / "d3", cfg, show_progress=False)
    # flat trajectories/<episode_id> folders are ambiguous once ids collide across scenes
    flat = tmp_path / "s4"
    shutil.copytree(rec, flat)
    for scene in list((flat / "trajectories").iterdir()):
        for ep in scene.iterdir():
            target = flat / "trajectories" / ep.name
            if not target.exists():
                shutil.move(str(ep), target)
        shutil.rmtree(scene)
    with pytest.raises(AQFError, match=r"episode id '0' belongs to \d+ episodes .*trajectories/<scene>/<episode_id>"):
        import_habitat(flat, tmp_path / "d4", cfg, show_progress=False)
    for d in ("d1", "d2", "d3", "d4"):
        assert not (tmp_path / d / "state.json").exists()  # nothing assembled from a bad source


def test_record_refuses_a_non_empty_folder(recorded, cfg):
    rec, _ = recorded
    with pytest.raises(AQFError, match="not an empty folder; pass --force"):
        record_habitat(rec, cfg, "objectnav", "train", 1)
