"""The vision tower's dense pretraining: frames and their per-token targets, the stage's outputs and
resume, and its use as phase 1 of the backbone's VL pretraining."""

import json

import numpy as np
import pytest
import torch

from aqf.cli import main
from aqf.config import load_config
from aqf.data.generate import generate_split
from aqf.data.vision_frames import (
    BACKGROUND,
    VISION_SCENE_BASE,
    render_vision_frames,
    token_coverage,
    vision_scene_index,
)
from aqf.errors import ConfigError
from aqf.model.backbone import build_tiny, load_backbone
from aqf.reproduce.report_setup import vision_markdown
from aqf.sim.objects import CATEGORIES

SMALL = ["sim.camera.width=96", "sim.camera.height=96"]
VISION_SMALL = [
    "train.vision.scenes=3",
    "train.vision.views_per_scene=8",
    "train.vision.eval_scenes=2",
    "train.vision.batch_size=8",
    "train.vision.save_steps=10",
    "train.vision.logging_steps=5",
    "train.vision.lr=3e-3",
]


def vision_args(out, steps: int) -> list[str]:
    """``aqf train vision`` arguments for a small run into ``out``: ``args[:3] + [other, ...args[4:]]``
    points the same run at another folder."""
    return [
        "train",
        "vision",
        "--out",
        str(out),
        "--steps",
        str(steps),
        *sum((["--set", o] for o in SMALL + VISION_SMALL), []),
    ]


def test_token_coverage_bins_each_pixel_into_its_token():
    cats = np.full((2, 8, 12), BACKGROUND, dtype=np.int8)
    cats[0, :, :6] = 3  # left half of frame 0 is category 3
    cats[1, :4, :] = 1  # top half of frame 1 is category 1
    cats[1, 4:, 9:] = 2  # bottom-right quarter-width block: category 2
    cov = token_coverage(cats, (2, 2), n_categories=4)  # tokens: TL, TR, BL, BR
    assert cov.shape == (2, 4, 4)
    np.testing.assert_allclose(cov[0, :, 3], [1, 0, 1, 0])
    np.testing.assert_allclose(cov[1, :, 1], [1, 1, 0, 0])
    np.testing.assert_allclose(cov[1, :, 2], [0, 0, 0, 0.5])
    assert (cov.sum(-1) <= 1 + 1e-6).all()
    with pytest.raises(ConfigError, match="token grid 9x2"):
        token_coverage(cats, (9, 2))


def assert_a_folder_from_before_the_setting_is_reused(args: list[str], old, setting: str) -> None:
    """Runs ``args`` (from :func:`vision_args`) into ``old``, deletes ``train.vision.<setting>`` from
    its record as a folder made before the setting existed, and checks that a re-run reuses it."""
    assert main([*args[:3], str(old), *args[4:]]) == 0
    record = json.loads((old / "run.json").read_text())
    del record["config"]["train"]["vision"][setting]
    (old / "run.json").write_text(json.dumps(record))
    before = (old / "metrics.json").read_text()
    assert main([*args[:3], str(old), *args[4:]]) == 0
    assert (old / "metrics.json").read_text() == before


def test_vision_frames_are_seeded_and_labelled_from_the_segmentation(sim_cfg):
    a = render_vision_frames(sim_cfg, "train", 2, 3, seed=4)
    b = render_vision_frames(sim_cfg, "train", 2, 3, seed=4)
    c = render_vision_frames(sim_cfg, "train", 2, 3, seed=4, stream=1)
    h, w = sim_cfg.camera.height, sim_cfg.camera.width
    assert a.images.shape == (6, h, w, 3) and a.images.dtype == np.uint8
    assert a.categories.shape == (6, h // 2, w // 2)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.categories, b.categories)
    assert not set(a.scene_seeds) & set(c.scene_seeds)  # the held-out stream uses other scenes
    assert (a.scene_seeds % 2 == 0).all()  # train-domain layout seeds (parity 0)
    labels = set(np.unique(a.categories).tolist())
    assert BACKGROUND in labels and labels - {BACKGROUND}  # walls and at least one object
    assert labels <= set(range(-1, len(CATEGORIES)))
    shifted = render_vision_frames(sim_cfg, "shifted", 1, 2, seed=4)
    assert (shifted.scene_seeds % 2 == 1).all()
    # far above the episode generators' layout indices ((seed * 16 + salt) * 100_000 + k)
    assert vision_scene_index(0, 0, 0) == VISION_SCENE_BASE > (10**6 * 16 + 16) * 100_000
    with pytest.raises(ConfigError, match="scenes and views_per_scene"):
        render_vision_frames(sim_cfg, "train", 0, 3, seed=0)


def test_vision_frames_rendered_by_two_workers_equal_the_single_process_ones(sim_cfg):
    """Each scene's draws are seeded by its global number, so splitting the scenes into chunks for
    worker processes changes nothing (9 scenes: three chunks of up to 4, in scene order)."""
    seen = []
    one = render_vision_frames(sim_cfg, "train", 9, 2, seed=3)
    two = render_vision_frames(sim_cfg, "train", 9, 2, seed=3, workers=2, progress=seen.append)
    np.testing.assert_array_equal(one.images, two.images)
    np.testing.assert_array_equal(one.categories, two.categories)
    np.testing.assert_array_equal(one.scene_seeds, two.scene_seeds)
    assert one.skipped_scenes == two.skipped_scenes
    assert seen == sorted(seen) and seen[-1] == len(two)  # progress per finished chunk, to the end
    with pytest.raises(ConfigError, match="workers must be >= 1"):
        render_vision_frames(sim_cfg, "train", 2, 2, seed=3, workers=0)


def test_vision_stage_learns_tokens_keeps_the_lm_and_resumes(tmp_path, capsys):
    out = tmp_path / "vision"
    args = ["train", "vision", "--out", str(out), *sum((["--set", o] for o in SMALL + VISION_SMALL), [])]
    assert main(args + ["--steps", "40"]) == 0
    assert "object-token category accuracy" in capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 40 and m["frames"] == {"train": 24, "heldout": 16, "shifted": 16}
    losses = [
        h["loss"]
        for h in json.loads((out / "checkpoints" / "checkpoint-40" / "trainer_state.json").read_text())["log_history"]
        if "loss" in h
    ]
    assert losses[-1] < 0.7 * losses[0]  # the dense targets are being fitted
    for key in ("heldout", "shifted"):
        s = m[key]
        assert s["object_tokens"] > 0 and 0 <= s["object_token_accuracy"] <= 1 and 0 <= s["presence_f1"] <= 1
    cfg = load_config("tiny", SMALL)
    fresh = build_tiny(cfg.backbone, seed=cfg.seed).model
    trained = load_backbone(out / "backbone").model
    for (name, a), (_, b) in zip(fresh.named_parameters(), trained.named_parameters()):
        moved = not torch.equal(a, b)
        assert moved == (".visual." in f".{name}"), name  # only the tower was trained; the LM is its init
    # a finished folder is reused as it is; another config is refused naming the difference
    assert main(args + ["--steps", "40"]) == 0
    assert json.loads((out / "metrics.json").read_text()) == m
    capsys.readouterr()
    assert main(args + ["--steps", "40", "--set", "train.vision.min_coverage=0.3"]) != 0
    assert "train.vision.min_coverage: 0.1 -> 0.3" in capsys.readouterr().err
    assert main(["train", "vision", "--out", str(tmp_path / "v0"), "--set", "train.vision.steps=0"]) != 0
    assert "needs steps >= 1" in capsys.readouterr().err
    v2 = ["train", "vision", "--out", str(tmp_path / "v2"), "--steps", "5", "--set", "backbone.source=/nonexistent"]
    assert main(v2) != 0
    assert "builds the in-project tiny backbone" in capsys.readouterr().err
    assert not (tmp_path / "v2").exists()  # refused before anything was written


def test_backbone_pretraining_starts_from_the_vision_phase(tmp_path):
    data = tmp_path / "train"
    generate_split("train", 2, data, load_config("tiny", SMALL), workers=1, show_progress=False)
    out = tmp_path / "run"
    overrides = SMALL + VISION_SMALL + ["train.vision.steps=10", "train.backbone.eval_rows=2"]
    args = ["train", "backbone", "--data", str(data), "--out", str(out), "--steps", "2"]
    assert main(args + sum((["--set", o] for o in overrides), [])) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["vision"]["steps"] == 10 and "object_token_accuracy" in m["vision"]["heldout"]
    assert json.loads((out / "run.json").read_text())["config"]["train"]["vision"]["steps"] == 10
    tower = load_backbone(out / "vision" / "backbone").model
    fresh = build_tiny(load_config("tiny", SMALL).backbone, seed=0).model
    vis = [n for n, _ in tower.named_parameters() if ".visual." in f".{n}"]
    t, f = dict(tower.named_parameters()), dict(fresh.named_parameters())
    assert any(not torch.equal(t[n], f[n]) for n in vis)  # the phase-1 tower is not the random init
    table = vision_markdown(m["vision"])  # the study report's phase-1 table
    acc = f"{100 * m['vision']['heldout']['object_token_accuracy']:.1f}%"
    assert "10 steps" in table and "| heldout |" in table and acc in table


def test_the_position_target_teaches_tokens_their_own_column_and_keeps_older_folders_reusable(tmp_path, capsys):
    out = tmp_path / "vision"
    args = vision_args(out, 120)
    assert main(args + ["--set", "train.vision.position_weight=1.0"]) == 0
    assert "own column" in capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    # 96 x 96 frames: a 3 x 3 merged-token grid, so guessing a column is right a third of the time
    chance = 1 / 3
    assert m["untrained_tower"]["heldout"]["token_column_accuracy"] < chance + 0.15
    assert m["heldout"]["token_column_accuracy"] > chance + 0.15
    assert "Own column" in vision_markdown(m)
    # the heads are discarded: the saved backbone is an ordinary one
    assert not any("column" in n for n, _ in load_backbone(out / "backbone").model.named_parameters())
    # a folder written before the target existed (no position_weight in its record) is the same run at 0
    old = tmp_path / "old"
    assert main(args[:3] + [str(old), "--steps", "5", *args[6:]]) == 0
    record = json.loads((old / "run.json").read_text())
    del record["config"]["train"]["vision"]["position_weight"]
    (old / "run.json").write_text(json.dumps(record))
    before = (old / "metrics.json").read_text()
    assert main(args[:3] + [str(old), "--steps", "5", *args[6:]]) == 0
    assert (old / "metrics.json").read_text() == before and "token_column_accuracy" not in before
    capsys.readouterr()
    assert main(args[:3] + [str(old), "--steps", "5", *args[6:], "--set", "train.vision.position_weight=0.5"]) != 0
    assert "position_weight" in capsys.readouterr().err
    assert main(args + ["--set", "train.vision.position_weight=-1"]) != 0
    assert "position_weight must be >= 0" in capsys.readouterr().err


def test_token_labels_are_the_presence_label_or_the_shares_themselves():
    from aqf.train.pretrain_vision import token_labels

    cov = np.array([[[0.0, 0.05, 0.4], [1.0, 0.1, 0.0]]], dtype=np.float32)  # (1 frame, 2 tokens, 3 categories)
    presence = token_labels(cov, "presence", 0.1)
    assert presence.dtype == torch.bool and presence.tolist() == [[[False, False, True], [True, True, False]]]
    coverage = token_labels(cov, "coverage", 0.1)
    assert coverage.dtype == torch.float16
    assert torch.allclose(coverage.float(), torch.from_numpy(cov), atol=1e-3)
    with pytest.raises(ConfigError, match="unknown train.vision.target 'masks'"):
        load_config("tiny", ["train.vision.target=masks"])


def test_the_coverage_target_trains_and_keeps_folders_from_before_it_reusable(tmp_path, capsys):
    out = tmp_path / "vision"
    args = vision_args(out, 5)
    assert main(args + ["--set", "train.vision.target=coverage"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert json.loads((out / "run.json").read_text())["config"]["train"]["vision"]["target"] == "coverage"
    assert np.isfinite(m["train_loss"]) and 0 <= m["heldout"]["object_token_accuracy"] <= 1
    capsys.readouterr()
    # the same folder with the other target is another run: refused, naming the setting
    assert main(args) != 0
    assert "target" in capsys.readouterr().err
    # a folder written before the setting existed is the same run as one at the default (presence)
    assert_a_folder_from_before_the_setting_is_reused(args, tmp_path / "old", "target")


def test_a_tower_learns_from_several_domains_and_older_folders_stay_reusable(tmp_path, capsys):
    out = tmp_path / "vision"
    args = vision_args(out, 5)
    mixed = ["--set", "train.vision.domains=[train,randomized]"]
    assert main(args + mixed) == 0
    m = json.loads((out / "metrics.json").read_text())
    # 3 scenes split 2 + 1 between the domains, 8 views each; the held-out sets do not change
    assert m["frames"] == {"train": 24, "heldout": 16, "shifted": 16}
    assert m["training_domains"] == ["train", "randomized"]
    assert "24 rendered train- and randomized-domain frames" in vision_markdown(m)
    record = json.loads((out / "run.json").read_text())
    assert record["config"]["train"]["vision"]["domains"] == ["train", "randomized"]
    capsys.readouterr()
    assert main(args) != 0  # the same folder with the training domain only is another run
    assert "domains" in capsys.readouterr().err
    # a folder written before the setting existed is the same run as one at the default (train only)
    assert_a_folder_from_before_the_setting_is_reused(args, tmp_path / "old", "domains")


@pytest.mark.parametrize(
    ("domains", "message"),
    [
        ("[train,shifted]", "may not hold 'shifted'"),
        ("[train,indoor]", "unknown domain"),
        ("[]", "one or more distinct domains"),
        ("[train,train]", "one or more distinct domains"),
    ],
)
def test_the_tower_refuses_bad_pretraining_domains(domains, message):
    with pytest.raises(ConfigError, match=message):
        load_config("tiny", [f"train.vision.domains={domains}"])


def test_frames_of_several_domains_concatenate_in_order(sim_cfg):
    from aqf.data.vision_frames import concat_frames

    a = render_vision_frames(sim_cfg, "train", 1, 2, seed=3)
    b = render_vision_frames(sim_cfg, "randomized", 1, 3, seed=3)
    both = concat_frames([a, b])
    assert len(both) == 5 and both.domain == "train+randomized"
    assert np.array_equal(both.images[:2], a.images) and np.array_equal(both.categories[2:], b.categories)
    assert concat_frames([a]) is a
    # the same layout in another look: same scene seed, other pixels
    assert a.scene_seeds[0] == b.scene_seeds[0] and not np.array_equal(a.images[0], b.images[0])
