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


@pytest.mark.parametrize("override, pattern", [
    ("sim.camera.width=abc", r"sim.camera.width' expects int"),
    ("sim.robot.radius=true", r"sim.robot.radius' expects float"),
    ("sim.render.backend=vulkan", r"sim.render.backend' must be one of"),
    ("sim.scene.width_range=[3]", r"sim.scene.width_range' expects 2 values"),
    ("sim.camera=5", r"'sim.camera' must be a mapping"),
])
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
