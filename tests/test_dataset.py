"""Dataset generation end to end: schema, card, labels, resumption after a kill, bad input, the
Habitat import round trip and the data CLI."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from aqf.cli import main
from aqf.config import load_config
from aqf.data import store
from aqf.data.chunks import chunk_at
from aqf.data.generate import generate_split
from aqf.data.grammar import parse
from aqf.data.habitat_import import import_habitat
from aqf.sim.episodes import save_episodes, to_habitat_position, yaw_to_habitat_quat
from aqf.sim.expert import run_expert
from aqf.sim.robot import Pose
from aqf.sim.scenarios import episode_file_meta, generate_episodes, goals_by_category

SMALL = ["sim.camera.width=64", "sim.camera.height=64", "data.dataset.episodes_per_shard=1"]
N_EP = 5


def small_cfg():
    return load_config("tiny", SMALL)


def arrow_table(path):
    table, _ = store.load_dataset_dir(path)
    return table.with_format("arrow")[:]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted generation (the kill/resume test compares against it)."""
    out = tmp_path_factory.mktemp("ref") / "ds"
    res = generate_split("train", N_EP, out, small_cfg(), workers=1, show_progress=False)
    assert res.rows > 0 and not res.already_complete
    return out


def test_generated_dataset_loads_and_is_labelled(reference):
    import datasets

    ds = datasets.load_from_disk(str(reference))
    assert ds.features == store.features(8) and len(ds) > 20
    row = ds[0]
    assert np.asarray(row["actions"]).shape == (8, 4) and len(row["mask"]) == 8 and row["image"].size == (64, 64)
    assert all(parse(t) is not None for t in ds["instruction"])  # every label parses
    assert set(ds["sample_kind"]) == {"expert", "recovery"}
    assert set(ds["split"]) == {"train"} and set(ds["domain"]) == {"train"}
    masks = np.asarray(ds["mask"])
    assert (masks[:, :-1] >= masks[:, 1:]).all()  # padding only at the end
    assert {"README.md", "samples.png", "episodes.json.gz", "aqf_dataset.json", "state.json"} <= {
        p.name for p in reference.iterdir()
    }
    assert not (reference / "shards").exists()
    card = (reference / "README.md").read_text()
    assert "## Labels by template" in card and "move_forward" in card and "rows:" in card
    m = json.loads((reference / "aqf_dataset.json").read_text())
    assert m["state"] == "complete" and m["rows"] == len(ds)
    # labeling version 2: episodes from the four short scenario generators, the labeling recorded
    from aqf.data.configuration_data import LABELING_VERSION
    from aqf.data.evidence import evidence_stats

    assert m["identity"]["labeling"]["version"] == LABELING_VERSION
    assert set(ds["scenario"]) <= {"fridge_far_target", "door_obstacle", "chair_turn_around", "table_sharp_turn"}
    assert len(set(ds["scenario"])) >= 3
    ev = evidence_stats(ds)
    assert "## What the frame explains" in card and f"{100 * ev['goal_visible_share']:.1f}%" in card
    assert 0.0 < ev["goal_visible_share"] <= 1.0


def test_rerun_of_a_complete_dataset_is_a_no_op(reference):
    before = {p.name: p.stat().st_mtime_ns for p in reference.iterdir()}
    res = generate_split("train", N_EP, reference, small_cfg(), workers=1, show_progress=False)
    assert res.already_complete and before == {p.name: p.stat().st_mtime_ns for p in reference.iterdir()}


def test_two_workers_give_the_same_rows(reference, tmp_path):
    generate_split("train", N_EP, tmp_path / "w2", small_cfg(), workers=2, show_progress=False)
    assert arrow_table(tmp_path / "w2").equals(arrow_table(reference))


def _cli(*args):
    return [sys.executable, "-m", "aqf.cli", *args]


def test_kill_then_resume_gives_the_same_dataset(reference, tmp_path):
    out = tmp_path / "ds"
    cmd = _cli(
        "data",
        "generate",
        "--split",
        "train",
        "--episodes",
        str(N_EP),
        "--workers",
        "1",
        "--quiet",
        "--out",
        str(out),
        *sum((["--set", s] for s in SMALL), []),
    )
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "shards" / "shard-00001").exists():
        if proc.poll() is not None:
            pytest.fail("generation finished before it could be interrupted")
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in (out / "shards").glob("shard-*"))
    assert 2 <= len(done) < N_EP and not (out / "state.json").exists()
    killed = tmp_path / "killed-copy"
    shutil.copytree(out, killed)
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    assert arrow_table(out).equals(arrow_table(reference))
    assert _episode_file(out) == _episode_file(reference)  # the replayed episodes, in order

    # a finished shard corrupted on disk: a clear error naming it, and nothing is deleted
    arrow = next((killed / "shards" / "shard-00000").glob("*.arrow"))
    arrow.write_bytes(arrow.read_bytes()[:100])
    before = sorted(str(p.relative_to(killed)) for p in killed.rglob("*"))
    with pytest.raises(store.DatasetFileError, match="shard-00000.*(corrupt|truncated)"):
        generate_split("train", N_EP, killed, small_cfg(), workers=1, show_progress=False)
    assert sorted(str(p.relative_to(killed)) for p in killed.rglob("*")) == before


def _episode_file(root: Path) -> dict:
    import gzip

    return json.loads(gzip.decompress((root / "episodes.json.gz").read_bytes()))


def test_generation_streams_shard_by_shard(tmp_path, monkeypatch):
    """The first shard is built after drawing only its own episodes, and only the current layouts'
    worlds are alive, however many episodes are asked for (10**7 here)."""
    import gc
    import weakref

    import aqf.data.generate as gen
    import aqf.sim.world as world_mod

    drawn, alive = [0], weakref.WeakSet()
    real_iter, real_init = gen.EpisodeStream._episodes, world_mod.World.__init__

    def counting_iter(self):
        for item in real_iter(self):
            drawn[0] += 1
            yield item

    def tracked_init(self, *a, **k):
        real_init(self, *a, **k)
        alive.add(self)

    class FirstShard(Exception):
        pass

    def first_shard(root, index, episodes, *a, **k):
        gc.collect()
        raise FirstShard(index, len(episodes), drawn[0], len(alive))

    monkeypatch.setattr(gen.EpisodeStream, "_episodes", counting_iter)
    monkeypatch.setattr(world_mod.World, "__init__", tracked_init)
    monkeypatch.setattr(gen, "_build_shard", first_shard)
    cfg = load_config("tiny", SMALL[:2] + ["data.dataset.episodes_per_shard=6"])
    with pytest.raises(FirstShard) as got:
        generate_split("train", 10**7, tmp_path / "big", cfg, workers=1, show_progress=False)
    index, n_eps, n_drawn, n_alive = got.value.args
    assert (index, n_eps) == (0, 6)
    assert n_drawn <= 6 + 3  # its 6, plus at most one more per other scenario of the round
    assert 1 <= n_alive <= 8  # four scenario generators, each a layout and its edited copy
    assert (tmp_path / "big" / "shards" / "episodes-00000.json.gz").exists()


def test_output_holding_another_dataset_is_refused(reference, tmp_path, capsys):
    manifest = (reference / "aqf_dataset.json").read_bytes()
    with pytest.raises(store.DatasetFileError, match="holds a different dataset.*split"):
        generate_split("shifted", N_EP, reference, small_cfg(), workers=1, show_progress=False)
    assert (reference / "aqf_dataset.json").read_bytes() == manifest
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    rc = main(["data", "generate", "--split", "train", "--episodes", "2", "--out", str(tmp_path / "other")])
    assert rc == 2 and "not empty" in capsys.readouterr().err
    assert [p.name for p in (tmp_path / "other").iterdir()] == ["notes.txt"]


def test_schema_mismatch_and_missing_dataset_are_clear_errors(tmp_path):
    import datasets

    datasets.Dataset.from_dict({"image": [1], "task": ["x"]}).save_to_disk(str(tmp_path / "bad"))
    with pytest.raises(store.DatasetFileError, match="does not match the sample schema: missing columns"):
        store.load_dataset_dir(tmp_path / "bad")
    with pytest.raises(store.DatasetFileError, match="does not exist"):
        store.load_dataset_dir(tmp_path / "nope")


def test_inspect_prints_stats_and_writes_a_grid(reference, tmp_path, capsys):
    assert main(["data", "inspect", str(reference), "--out", str(tmp_path / "g.png"), "--samples", "4"]) == 0
    out = capsys.readouterr().out
    assert "template" in out and "direction" in out and "rows" in out
    from PIL import Image

    assert Image.open(tmp_path / "g.png").size[0] > 0


# ----------------------------------------------------------------------------- Habitat import
def _habitat_dir(root: Path, cfg, nan_at: int | None = None):
    """Records expert rollouts in the Habitat layout: frames and agent states every 0.5 s."""
    eps, worlds, stats = generate_episodes("objectnav", "train", 2, 3, cfg.sim)
    save_episodes(root / "episodes.json.gz", eps, goals_by_category(eps, worlds), episode_file_meta(cfg.sim, 3, stats))
    truth = {}
    for ep in eps:
        w = worlds[ep.scene_id]
        roll = run_expert(w, Pose(*ep.start), ep.object_category)
        poses = roll.poses[::10]  # every 0.5 s (sim_dt 0.05)
        d = root / "trajectories" / ep.episode_id / "rgb"
        d.mkdir(parents=True)
        r = w.renderer()
        from PIL import Image

        for i, p in enumerate(poses):
            Image.fromarray(r.rgb(*p)).save(d / f"{i:05d}.png")
        geo = w.grid.distances_at(w.goals(ep.object_category).field, poses[:, :2])
        pos = [to_habitat_position(x, y) for x, y, _ in poses]
        if nan_at is not None:
            pos[nan_at][2] = float("nan")
        (d.parent / "poses.json").write_text(
            json.dumps(
                {
                    "position": pos,
                    "rotation": [yaw_to_habitat_quat(p[2]) for p in poses],
                    "time_s": (0.5 * np.arange(len(poses))).tolist(),
                    "geodesic_distance": geo.tolist(),
                }
            )
        )
        truth[ep.episode_id] = (poses, geo)
        w.close()
    return truth


def test_import_habitat_round_trip(tmp_path):
    cfg = small_cfg()
    truth = _habitat_dir(tmp_path / "hab", cfg)
    n, stats = import_habitat(tmp_path / "hab", tmp_path / "ds", cfg, show_progress=False)
    table, _ = store.load_dataset_dir(tmp_path / "ds")
    assert n == len(table) > 0 and stats["episodes_without_trajectory"] == 0
    for row in table:
        poses, geo = truth[row["episode_id"]]
        i = row["step"]
        want = chunk_at(poses, i, stride=1, horizon=8, remaining=geo, start_distance=geo[0])
        np.testing.assert_allclose(np.asarray(row["actions"]), want.actions, atol=1e-4)
        assert row["mask"] == want.mask.tolist()
        np.testing.assert_allclose(row["progress"], want.progress, atol=1e-4)
        np.testing.assert_allclose(row["pose"][:2], poses[i, :2], atol=1e-6)
        assert parse(row["instruction"]) is not None and row["label_source"] == "rule-motion-only"
    # re-running is a no-op; a NaN pose is an error naming the file and the step
    assert import_habitat(tmp_path / "hab", tmp_path / "ds", cfg, show_progress=False)[1] == {"already_complete": True}
    _habitat_dir(tmp_path / "bad", cfg, nan_at=3)
    with pytest.raises(store.DatasetFileError, match=r"poses.json.*NaN or inf at step 3"):
        import_habitat(tmp_path / "bad", tmp_path / "ds-bad", cfg, show_progress=False)
