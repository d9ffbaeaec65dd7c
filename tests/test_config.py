from pathlib import Path

import pytest

from aqf.config import dump_yaml, load_config
from aqf.errors import ConfigError


def test_tiny_preset_loads_with_overrides():
    cfg = load_config("tiny", ["sim.camera.width=128", "seed=7", "sim.robot.max_speed=0.4"])
    assert cfg.sim.camera.width == 128 and cfg.seed == 7 and cfg.sim.robot.max_speed == 0.4
    assert cfg.preset == "tiny"
    assert "width: 128" in dump_yaml(cfg)


def test_unknown_key_is_named_with_suggestion():
    with pytest.raises(ConfigError, match=r"unknown config key 'sim.camera.widht'.*'width'"):
        load_config("tiny", ["sim.camera.widht=3"])


@pytest.mark.parametrize(
    "override, pattern",
    [
        ("sim.camera.width=abc", r"sim.camera.width' expects int"),
        ("sim.robot.radius=true", r"sim.robot.radius' expects float"),
        ("sim.render.backend=vulkan", r"sim.render.backend' must be one of"),
        ("sim.scene.width_range=[3]", r"sim.scene.width_range' expects 2 values"),
        ("sim.camera=5", r"'sim.camera' must be a mapping"),
        ("backbone.vision_runner=bogus", r"backbone.vision_runner' must be one of \['auto', 'fixed_grid', 'tower'\]"),
        ("train.policy.compile=maybe", r"train.policy.compile' expects bool"),
        ("train.policy.compile_parts=[language_model,lm]", r"train.policy.compile_parts has unknown part 'lm'"),
    ],
)
def test_wrong_types_name_the_key(override, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_config("tiny", [override])


def test_invalid_values_rejected_with_section():
    with pytest.raises(ConfigError, match=r"sim.robot: radius must be in"):
        load_config("tiny", ["sim.robot.radius=-1"])
    with pytest.raises(ConfigError, match="unknown preset 'tinny'.*did you mean 'tiny'"):
        load_config("tinny")
    with pytest.raises(ConfigError, match="must look like key.path=value"):
        load_config("tiny", ["sim.camera.width"])


def test_exponent_floats_without_a_dot_are_floats():
    """YAML 1.1 reads 1e-3 as a string; a float key takes it as the number it is."""
    cfg = load_config("tiny", ["train.policy.lr=1e-3", "sim.robot.radius=2E-1"])
    assert cfg.train.policy.lr == 0.001 and cfg.sim.robot.radius == 0.2
    with pytest.raises(ConfigError, match="train.policy.lr' expects float, got str 'fast'"):
        load_config("tiny", ["train.policy.lr=fast"])


def test_presets_enable_the_main_instruction_training_configuration():
    from aqf.model.interfaces import build_interface
    from aqf.model.policy import DiffusionPolicyHead

    for name in ("tiny", "paper"):
        tp = load_config(name).train.policy
        s = tp.schedules
        assert s.r_loss_weight.kind == "cosine" and s.r_loss_weight.start > s.r_loss_weight.stop  # high -> low
        assert s.format_weight.start > 0 and s.margin_weight.start > 0
        df, aqf = tp.batch_for("direct_fusion"), tp.batch_for("action_qformer")
        assert df[0] * df[1] == aqf[0] * aqf[1]  # same effective batch
    paper = load_config("paper")
    assert paper.train.policy.batch_for("direct_fusion") == (16, 4) and paper.train.policy.batch_for(
        "action_qformer"
    ) == (8, 8)
    assert (
        paper.train.policy.steps == 6000 and paper.backbone.max_pixels == 200_000 and paper.backbone.dtype == "bfloat16"
    )
    assert paper.policy.action_qformer.num_queries == 16 and paper.policy.action_qformer.num_layers == 4
    # the paper's action side builds at the 3B backbone's width (2048)
    iface = build_interface(paper.policy.action_qformer, 2048, 2048)
    head = DiffusionPolicyHead(paper.policy.head, paper.policy.action_qformer.d_model)
    assert iface.queries.shape == (16, 1024) and head.projector[1].in_features == 1024


def test_shipped_presets_and_deepspeed_configs_resolve_from_the_package(tmp_path):
    import aqf
    from aqf.config import config_dir, list_presets
    from aqf.errors import AQFError
    from aqf.train.commands import resolve_deepspeed

    assert config_dir().is_relative_to(Path(aqf.__file__).parent)
    assert {"tiny", "study", "paper"} <= set(list_presets())
    shipped = Path(resolve_deepspeed("zero2"))
    assert shipped.is_file() and shipped.is_relative_to(Path(aqf.__file__).parent)
    own = tmp_path / "ds.json"
    own.write_text("{}")
    assert resolve_deepspeed(str(own)) == str(own)
    with pytest.raises(AQFError, match="shipped: zero2"):
        resolve_deepspeed("zero9")


def test_one_horizon_for_data_policy_and_evaluation():
    """``policy.head.horizon`` is the one field; the data side follows it, a conflicting value is an
    error naming both keys, and a record holding the derived key (every saved config does) loads."""
    from aqf.config import AQFConfig, from_dict, to_dict

    cfg = load_config("tiny", ["policy.head.horizon=16"])
    assert cfg.data.sampling.horizon == 16
    with pytest.raises(ConfigError, match=r"data.sampling.horizon = 16 differs from policy.head.horizon = 8"):
        load_config("tiny", ["data.sampling.horizon=16"])
    with pytest.raises(ConfigError, match=r"must be divisible by 2\^\(levels-1\) = 4"):
        load_config("tiny", ["policy.head.horizon=6"])  # the U-Net halves it twice
    record = to_dict(cfg)
    assert record["data"]["sampling"]["horizon"] == 16
    assert from_dict(AQFConfig, record) == cfg
    record["data"]["sampling"]["horizon"] = 8
    with pytest.raises(ConfigError, match="follows policy.head.horizon"):
        from_dict(AQFConfig, record)
