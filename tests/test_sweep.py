"""The action-pressure sweep (aqf.reproduce.sweep): its cells and their configs, the verdict rule,
the measures' pieces, the warm start and the backbone's learning-rate multiplier it relies on."""

import numpy as np
import pytest

from aqf.config import load_config
from aqf.errors import AQFError, ConfigError
from aqf.reproduce.configuration_reproduce import PressureSweepConfig
from aqf.reproduce.sweep import SweepCell, cell_overrides, grad_norm_summary, sweep_cells, token_drift
from aqf.reproduce.sweep_report import breaks, degraded, table_rows, verdicts
from small import SMALL_MODEL, save_small_policy


def test_cells_are_a_reference_then_the_grid_by_rising_pressure():
    sc = PressureSweepConfig(r_end=[0.0, 0.2], backbone_lr_scale=[10.0, 1.0])
    cells = sweep_cells(sc, ("direct_fusion", "action_qformer"), 0.2)
    names = [(c.interface, c.name) for c in cells]
    assert names[:5] == [
        ("direct_fusion", "reference"),
        ("direct_fusion", "r0.2-lr1"),
        ("direct_fusion", "r0-lr1"),
        ("direct_fusion", "r0.2-lr10"),
        ("direct_fusion", "r0-lr10"),
    ]
    assert len(cells) == 10 and cells[5].is_reference and cells[5].interface == "action_qformer"
    assert cells[0].routing == "action_update_blocked" and cells[1].routing == "full_update"


def test_a_cells_overrides_make_a_valid_config_of_its_pressure(tmp_path):
    cell = SweepCell("direct_fusion", "full_update", 0.05, 3.0)
    cfg = load_config("study", SMALL_MODEL + cell_overrides(cell, 200, tmp_path / "warm"))
    tp = cfg.train.policy
    assert tp.routing == "full_update" and tp.steps == 200 and tp.schedules.r_loss_weight.end == 0.05
    assert tp.backbone_lr_scale == 3.0 and tp.init_from == str(tmp_path / "warm") and not tp.compile
    assert tp.schedules.r_loss_weight.start == load_config("study").train.policy.schedules.r_loss_weight.start


def test_the_study_preset_sweeps_the_issues_grid_and_direct_fusion_reads_the_image_latent():
    cfg = load_config("study")
    sc = cfg.reproduce.sweep
    assert sc.enabled and sc.r_end == [0.2, 0.05, 0.0] and sc.backbone_lr_scale == [1.0, 3.0, 10.0]
    assert cfg.policy.direct_fusion.visual_source == "image_latent"
    assert cfg.policy.action_qformer.visual_source == "vision_encoder"
    assert cfg.backbone.hidden_layer == 0 and cfg.backbone.image_latent_layer == -1
    assert cfg.reproduce.extra_direct_fusion_sources == ["vision_encoder"]
    from aqf.reproduce.study import Study

    names = [s.name for s in Study.create("study", "/nonexistent", []).specs]
    assert names[:3] == [
        "direct_fusion-full_update",
        "action_qformer-full_update",
        "direct_fusion-full_update-vision_encoder",
    ]
    assert [s.name for s in Study.create("tiny", "/nonexistent", []).specs if s.visual_source] == []


@pytest.mark.parametrize(
    "override, message",
    [
        ("reproduce.sweep.r_end=[0.2, 0.2]", "repeats a value"),
        ("reproduce.sweep.r_end=[1.5]", "must be in \\[0, 1\\]"),
        ("reproduce.sweep.backbone_lr_scale=[0]", "must be in \\(0, 100\\]"),
        ("reproduce.sweep.steps=0", "steps must be >= 1"),
        ("reproduce.extra_direct_fusion_sources=[pixels]", "unknown reproduce.extra_direct_fusion_sources"),
        ("train.policy.backbone_lr_scale=0", "backbone_lr_scale must be in"),
    ],
)
def test_bad_sweep_settings_are_refused_with_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config("study", [override])


def _cell(name, ood, ood_iv, direc, dir_iv, majority=0.3, iface="direct_fusion", lr=1.0, r=0.2):
    return {
        "interface": iface,
        "cell": name,
        "r_end": r,
        "backbone_lr_scale": lr,
        "generation": {
            "ood_rate": ood,
            "ood_interval": ood_iv,
            "direction_accuracy": direc,
            "direction_interval": dir_iv,
            "majority_direction_baseline": majority,
        },
        "given_instruction": {"direction_agreement": 0.9, "direction_interval": [0.85, 0.93]},
        "grad_norm": {"backbone_action": 0.1, "backbone_language": 1.0},
        "separation": None,
        "drift": {},
    }


def test_the_verdict_rule_breaks_degrades_and_refuses_a_failed_reference():
    ref = _cell("reference", 0.0, [0.0, 0.02], 0.5, [0.44, 0.56])
    ood = _cell("r0-lr10", 0.8, [0.74, 0.85], 0.1, [0.07, 0.14], lr=10.0, r=0.0)
    half_ood_inside = _cell("r0-lr3", 0.5, [0.0, 0.6], 0.4, [0.3, 0.5], lr=3.0, r=0.0)
    worse = _cell("r0.05-lr1", 0.0, [0.0, 0.02], 0.35, [0.30, 0.40], r=0.05)
    same = _cell("r0.2-lr1", 0.01, [0.0, 0.03], 0.49, [0.43, 0.55])
    assert breaks(ood, ref) and not breaks(half_ood_inside, ref) and not breaks(worse, ref)
    assert degraded(worse, ref) and not degraded(same, ref)
    v = verdicts([ref, same, worse, half_ood_inside, ood])["direct_fusion"]
    assert v["broken_cells"] == ["r0-lr10"] and v["degraded_cells"] == ["r0.05-lr1"]
    assert "first at r end 0 with the backbone at x10" in v["statement"]
    calm = verdicts([ref, same])["direct_fusion"]
    assert calm["broken_cells"] == [] and "does not break in any of the 1 cells" in calm["statement"]
    failed = _cell("reference", 0.9, [0.8, 0.95], 0.05, [0.02, 0.1])
    v = verdicts([failed, ood])["direct_fusion"]
    assert v["reference_failed"] and "no verdict" in v["statement"]
    rows = table_rows([ref, ood])
    assert rows[0][7] == "0 (reference)" and rows[1][2].startswith("80.0% [74.0, 85.0]") and rows[1][7] == "n/a"


def test_grad_norm_summary_weights_each_loss_by_its_share():
    hist = [
        {
            "step": 10,
            "grad_norm/backbone_action": 0.2,
            "grad_norm/backbone_language": 2.0,
            "schedule/r_loss_weight": 0.5,
        },
        {
            "step": 20,
            "grad_norm/backbone_action": 0.4,
            "grad_norm/backbone_language": 4.0,
            "schedule/r_loss_weight": 0.0,
        },
        {"step": 20, "loss": 1.0},
    ]
    g = grad_norm_summary(hist)
    assert g["logged_steps"] == 2 and g["backbone_action"] == pytest.approx(0.3)
    assert g["weighted_action"] == pytest.approx((0.5 * 0.2 + 1.0 * 0.4) / 2)
    assert g["weighted_language"] == pytest.approx((0.5 * 2.0 + 0.0) / 2)
    assert grad_norm_summary([{"loss": 1.0}]) == {"logged_steps": 0}


def test_token_drift_is_zero_against_itself_and_refuses_other_tokenisations():
    rng = np.random.default_rng(0)
    h = rng.normal(size=(5, 8))
    d = token_drift(h, h)
    assert d["drift_energy_mean"] == 0.0 and d["cosine_mean"] == pytest.approx(1.0)
    assert token_drift(h + 1.0, h)["drift_energy_mean"] == pytest.approx(1.0)
    with pytest.raises(AQFError, match="tokenised the reference's rows differently"):
        token_drift(h[:4], h)


def test_warm_start_loads_a_policy_and_refuses_another_interface(tmp_path):
    import torch

    from aqf.model.modeling_vla import NavVLA
    from aqf.train.train_policy import warm_start

    src = save_small_policy(tmp_path / "run" / "policy", ["seed=3"])
    cfg = load_config("tiny", SMALL_MODEL)
    model = NavVLA.from_config(cfg.policy, cfg.backbone, "full_update", cfg.seed)
    before = {k: v.clone() for k, v in model.interface.state_dict().items()}
    warm_start(model, tmp_path / "run")  # a run folder: its finished policy
    from aqf.model.modeling_vla import load_policy

    theirs = load_policy(src).model
    for k, v in model.interface.state_dict().items():
        torch.testing.assert_close(v, theirs.interface.state_dict()[k])
    assert any(not torch.equal(v, before[k]) for k, v in model.interface.state_dict().items())
    cfg_df = load_config("tiny", SMALL_MODEL + ["policy.interface=direct_fusion"])
    df = NavVLA.from_config(cfg_df.policy, cfg_df.backbone, "full_update", cfg_df.seed)
    with pytest.raises(AQFError, match="holds a action_qformer policy, but this run trains direct_fusion"):
        warm_start(df, src)
    with pytest.raises(AQFError, match="is not a policy folder"):
        warm_start(df, tmp_path)
