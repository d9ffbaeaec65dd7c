"""The backbone's vision-language pretraining stage: CLI smoke run with resume, decoding of a learnt
instruction through the grammar, and (slow) grounding accuracy well above the majority answer."""

import json

import numpy as np
import pytest
import torch

from aqf.cli import main
from aqf.config import load_config
from aqf.data.generate import generate_split
from aqf.model.backbone import build_tiny, load_backbone
from aqf.model.decoding import generate_instructions
from aqf.model.losses import language_loss
from aqf.model.sequence import SequenceBuilder
from small import VL_FROM_SCRATCH

SMALL = ["sim.camera.width=96", "sim.camera.height=96", "data.dataset.episodes_per_shard=2", *VL_FROM_SCRATCH]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("vl") / "train"
    generate_split("train", 3, out, load_config("tiny", SMALL), workers=1, show_progress=False)
    return out


def test_train_backbone_cli_smoke_and_resume(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "train",
        "backbone",
        "--data",
        str(data_dir),
        "--out",
        str(out),
        "--set",
        "train.backbone.eval_rows=4",
        "--set",
        "train.backbone.save_steps=3",
        "--set",
        "train.backbone.logging_steps=1",
        *sum((["--set", s] for s in VL_FROM_SCRATCH), []),
    ]
    assert main(args + ["--steps", "3"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 3 and m["resumed_from"] is None and np.isfinite(m["train_loss"])
    ev = m["eval"]["train_domain_heldout"]
    assert 0.0 <= ev["grounding_accuracy"] <= 1.0 and 0.0 <= ev["instruction_ood_rate"] <= 1.0
    assert "grounding accuracy" in capsys.readouterr().out
    _check_competence(m["instruction"]["val"])
    assert m["command"].startswith("aqf train backbone") and m["wall_seconds"] >= m["train_seconds"]
    assert load_backbone(out / "backbone").model.config.model_type == "qwen2_5_vl"
    assert any((out / "logs").rglob("events.out.tfevents*"))  # TensorBoard logs
    assert main(args + ["--steps", "5"]) == 0  # resumes from checkpoint-3
    m2 = json.loads((out / "metrics.json").read_text())
    assert m2["resumed_from"].endswith("checkpoint-3") and m2["steps"] == 5


def test_backbone_resume_after_interruption_is_exact(data_dir, tmp_path):
    """The Trainer's own resume loaded none of the Qwen2.5-VL weights (transformers 5 saves the original
    key names), so a resumed run silently restarted from the initial weights; now it continues."""
    from safetensors.torch import load_file
    from transformers import TrainerCallback

    from aqf.train.pretrain_backbone import pretrain_backbone

    class Interrupt(TrainerCallback):
        def on_step_end(self, args, state, control, **kw):
            if state.global_step == 5:  # checkpoint-3 exists, steps 4-5 are lost
                raise KeyboardInterrupt

    sets = SMALL + [
        "train.backbone.eval_rows=2",
        "train.backbone.save_steps=3",
        "train.backbone.logging_steps=1",
        "backbone.max_pixels=3136",
    ]
    cfg = lambda *extra: load_config("tiny", sets + list(extra))
    full, cut = tmp_path / "full", tmp_path / "cut"
    m_full = pretrain_backbone(data_dir, full, cfg(), steps=6)
    with pytest.raises(KeyboardInterrupt):
        pretrain_backbone(data_dir, cut, cfg(), steps=6, callbacks=[Interrupt()])
    m_cut = pretrain_backbone(data_dir, cut, cfg(), steps=6)
    assert m_cut["resumed_from"].endswith("checkpoint-3")

    def step_losses(run):
        state = json.loads((run / "checkpoints" / "checkpoint-6" / "trainer_state.json").read_text())
        return {h["step"]: h["loss"] for h in state["log_history"] if "loss" in h}

    assert step_losses(full) == step_losses(cut) and sorted(step_losses(full)) == [1, 2, 3, 4, 5, 6]
    assert m_cut["train_loss"] == m_full["train_loss"]  # the whole run, not the resumed part
    a, b = load_file(full / "backbone" / "model.safetensors"), load_file(cut / "backbone" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # batches encoded in this process (data.dataset.workers 1) instead of a DataLoader worker: the same run
    inline = tmp_path / "inline"
    pretrain_backbone(data_dir, inline, cfg("data.dataset.workers=1"), steps=6)
    c = load_file(inline / "backbone" / "model.safetensors")
    assert step_losses(inline) == step_losses(full) and all(torch.equal(a[k], c[k]) for k in a)


def _check_competence(c: dict) -> None:
    """The competence report is consistent with its own confusion matrix."""
    conf = c["confusion"]
    labels = {d: sum(row.values()) for d, row in conf.items()}
    assert sum(labels.values()) == c["rows"] >= 1
    assert c["majority_direction_baseline"] == pytest.approx(max(labels.values()) / c["rows"])
    assert c["direction_accuracy"] == pytest.approx(sum(conf[d].get(d, 0) for d in conf) / c["rows"])
    assert 0.0 <= c["ood_rate"] <= 1.0 and 0.0 <= c["name_the_goal_baseline"] <= 1.0
    groups = c["by_goal_evidence"]  # the groups partition the rows and their hits add up to the whole
    assert sum(g["rows"] for g in groups.values()) == c["rows"]
    hits = sum(g["direction_accuracy"] * g["rows"] for g in groups.values())
    assert hits == pytest.approx(c["direction_accuracy"] * c["rows"])


def test_backbone_evaluate_reports_the_competence_of_a_saved_backbone(data_dir, tmp_path, capsys):
    ck = tmp_path / "ck"
    assert main(["backbone", "build-tiny", "--out", str(ck)]) == 0
    rep = tmp_path / "competence.json"
    assert (
        main(
            [
                "backbone",
                "evaluate",
                str(ck),
                "--val",
                str(data_dir),
                "--shifted",
                str(data_dir),
                "--out",
                str(rep),
                "--set",
                "train.backbone.eval_rows=6",
            ]
        )
        == 0
    )
    r = json.loads(rep.read_text())
    assert set(r["instruction"]) == {"val", "shifted"} and r["instruction"]["val"]["rows"] == 6
    _check_competence(r["instruction"]["val"])
    assert "majority direction" in capsys.readouterr().out
    # a dataset labeled otherwise than the configuration is refused, and nothing is written
    assert (
        main(
            [
                "backbone",
                "evaluate",
                str(ck),
                "--val",
                str(data_dir),
                "--out",
                str(tmp_path / "x.json"),
                "--set",
                "data.labeler.horizon_steps=4",
            ]
        )
        == 2
    )
    assert "labeled differently" in capsys.readouterr().err and not (tmp_path / "x.json").exists()


def test_train_backbone_from_a_local_checkpoint_folder(data_dir, tmp_path):
    """--backbone PATH: a saved checkpoint in the HF layout (as a downloaded Qwen2.5-VL would be)."""
    ck = tmp_path / "ck"
    assert main(["backbone", "build-tiny", "--out", str(ck)]) == 0
    out = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "backbone",
                "--backbone",
                str(ck),
                "--data",
                str(data_dir),
                "--out",
                str(out),
                "--steps",
                "2",
                "--set",
                "train.backbone.eval_rows=2",
            ]
        )
        == 0
    )
    trained = load_backbone(out / "backbone")
    fresh = load_backbone(ck)
    assert trained.ids == fresh.ids
    moved = [
        n
        for (n, a), (_, b) in zip(trained.model.named_parameters(), fresh.model.named_parameters())
        if not torch.equal(a, b)
    ]
    assert moved  # training started from ck and changed it


def test_a_vision_lr_scale_of_zero_freezes_the_tower_and_trains_the_language_model(data_dir, tmp_path, capsys):
    ck = tmp_path / "ck"
    assert main(["backbone", "build-tiny", "--out", str(ck)]) == 0
    out = tmp_path / "run"
    args = ["train", "backbone", "--backbone", str(ck), "--data", str(data_dir), "--steps", "2"]
    common = ["--set", "train.backbone.eval_rows=2", "--set", "train.backbone.lr=0.01"]
    assert main(args + common + ["--out", str(out), "--set", "train.backbone.vision_lr_scale=0"]) == 0
    trained, fresh = load_backbone(out / "backbone"), load_backbone(ck)
    before = dict(fresh.model.named_parameters())
    moved = {n for n, p in trained.model.named_parameters() if not torch.equal(p, before[n])}
    vision = {n for n in before if ".visual." in f".{n}"}
    assert vision and not moved & vision  # every tower weight (patch embedding, blocks, merger) as it was
    assert any("language_model" in n for n in moved)
    # the frozen tower ran once per distinct frame; without its feature cache the run is the same
    cached = json.loads((out / "metrics.json").read_text())
    tf = cached["frozen_tower_features"]
    batch = load_config("tiny", []).train.backbone.batch_size
    assert tf["frames"] == tf["misses"] >= 1 and tf["hits"] + tf["misses"] == 2 * batch
    plain = tmp_path / "plain"
    no_cache = ["--set", "train.backbone.frozen_tower_cache_mb=0"]
    assert main(args + common + ["--out", str(plain), "--set", "train.backbone.vision_lr_scale=0"] + no_cache) == 0
    uncached = json.loads((plain / "metrics.json").read_text())
    assert uncached["frozen_tower_features"] is None
    assert uncached["train_loss"] == pytest.approx(cached["train_loss"], rel=1e-5)
    weights = dict(trained.model.named_parameters())
    for n, p in load_backbone(plain / "backbone").model.named_parameters():  # the same to float rounding
        torch.testing.assert_close(p, weights[n], rtol=1e-4, atol=1e-5)
    capsys.readouterr()
    bad = ["--set", "train.backbone.vision_lr_scale=-1"]
    assert main(args + ["--out", str(tmp_path / "bad")] + bad) == 2
    assert "vision_lr_scale must be in [0, 10]" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_a_learnt_instruction_decodes_and_parses():
    """Overfitting one (image, task) -> instruction pair: greedy decoding reproduces it between the
    boundary tokens, and the grammar parses it (not OOD)."""
    from aqf.model.configuration_backbone import BackboneConfig

    cfg = BackboneConfig(min_pixels=3136, max_pixels=19600)
    bb = build_tiny(cfg, seed=0)
    sb = SequenceBuilder(bb.processor, cfg)
    img = np.random.default_rng(0).integers(0, 255, (96, 96, 3), dtype=np.uint8)
    batch = sb.collate([sb.encode(img, "find the fridge", "make a sharp left turn")])
    labels = batch.pop("labels")
    opt = torch.optim.AdamW(bb.model.parameters(), lr=3e-3)
    bb.model.train()
    torch.manual_seed(0)
    for _ in range(60):
        loss = language_loss(bb.model(**batch).logits, labels, bb.ids.instr_start, bb.ids.instr_end).total
        loss.backward()
        opt.step()
        opt.zero_grad()
    bb.model.eval()
    g = generate_instructions(bb.model, bb.tokenizer, sb.collate([sb.encode_prompt(img, "find the fridge")], "left"))
    assert g.texts == ["make a sharp left turn"] and g.ood == [False]
    assert g.instructions[0].template == "sharp_turn" and g.instructions[0].side == "left"
    assert bool(g.pack.has_end[0]) and g.pack.instruction_mask.sum() == len(g.pack.instruction_positions[0])


@pytest.mark.slow
def test_pretraining_raises_grounding_accuracy_well_above_the_majority_answer(tmp_path):
    """The README's measured run (about 30 min on 2 cores): 320 training episodes (seed 7), 6000 steps,
    evaluated on 400 rows of 84 episodes from other layouts (seed 0). Measured: 51.2% against a
    majority answer of 37.2%; a 1500-step run stays at the majority rate."""
    from aqf.train.pretrain_backbone import pretrain_backbone

    cfg = load_config("tiny", VL_FROM_SCRATCH)  # eval_rows 400, batch 8, no vision phase: as measured
    generate_split("train", 320, tmp_path / "pretrain", cfg, seed=7, show_progress=False)
    generate_split("train", 84, tmp_path / "val", cfg, seed=0, show_progress=False)
    m = pretrain_backbone(tmp_path / "pretrain", tmp_path / "run", cfg, val=tmp_path / "val", steps=6000)
    ev = m["eval"]["train_domain_heldout"]
    assert ev["grounding_accuracy"] >= ev["grounding_majority_baseline"] + 0.1, ev
    assert ev["instruction_ood_rate"] <= 0.05, ev
