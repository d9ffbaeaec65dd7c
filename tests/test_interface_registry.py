"""The interface registry: a third interface registered from outside the package (a config class, a
module and one call) trains, evaluates and is named in the comparison table; the built-in ones and
their ablations come from the same registry."""

from dataclasses import dataclass

import pytest
import torch
from torch import nn

from aqf.config import load_config
from aqf.data.generate import generate_split
from aqf.errors import ConfigError
from aqf.model.interfaces import (
    AttentionStackConfig,
    InterfaceOutput,
    InterfaceSpec,
    all_ablations,
    display_name,
    interface_names,
    register_interface,
    unregister_interface,
)
from small import SMALL_DATA, SMALL_MODEL


@dataclass
class MeanPoolConfig(AttentionStackConfig):
    """A deliberately small interface: z = W [mean(H_I); mean(H_S)]."""

    d_model: int = 32


class MeanPool(nn.Module):
    def __init__(self, cfg: MeanPoolConfig, d_image: int, d_text: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.image_in, self.text_in = nn.Linear(d_image, cfg.d_model), nn.Linear(d_text, cfg.d_model)
        self.readout = nn.Linear(2 * cfg.d_model, cfg.d_model)

    def forward(self, pack, need_weights: bool = False) -> InterfaceOutput:
        def masked_mean(x, mask):
            m = mask.unsqueeze(-1).to(x.dtype)
            return (x * m).sum(1) / m.sum(1).clamp_min(1.0)

        img = self.image_in(pack.image(self.cfg.visual_source))
        ins = self.text_in(pack.instruction)
        i_img, i_ins = masked_mean(img, pack.image_mask), masked_mean(ins, pack.instruction_mask)
        return InterfaceOutput(self.readout(torch.cat([i_img, i_ins], -1)), i_ins, i_img, torch.cat([img, ins], 1))


@pytest.fixture
def mean_pool():
    spec = register_interface(
        InterfaceSpec("mean_pool", "Mean pooling", "MP", MeanPoolConfig, MeanPool, {"mean_pool_narrow": ()})
    )
    yield spec
    unregister_interface("mean_pool")


def test_built_in_interfaces_and_ablations_come_from_the_registry():
    assert interface_names()[:2] == ("direct_fusion", "action_qformer")
    assert all_ablations()["query_only"] == ("policy.interface=action_qformer", "policy.action_qformer.query_only=true")
    assert display_name("action_qformer") == "Action QFormer"
    with pytest.raises(ConfigError, match="unknown policy.interface 'mean_pool'"):
        load_config("tiny", ["policy.interface=mean_pool"])
    with pytest.raises(ConfigError, match="already registered"):
        register_interface(InterfaceSpec("direct_fusion", "again", "X", MeanPoolConfig, MeanPool))
    with pytest.raises(ConfigError, match="built in"):
        unregister_interface("action_qformer")


def test_a_registered_interface_trains_evaluates_and_is_named_in_the_table(mean_pool, tmp_path, capsys):
    from aqf.cli import main
    from aqf.eval.evaluate import evaluate_closed_loop
    from aqf.eval.results import compare_runs

    data = tmp_path / "data"
    generate_split("train", 2, data, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    sets = [*SMALL_MODEL, "policy.registered.mean_pool={d_model: 16}", "train.policy.batch_setup.mean_pool=[2,1]"]
    args = ["train", "policy", "--data", str(data), "--out", str(tmp_path / "run"), "--steps", "2", "--interface"]
    assert main([*args, "mean_pool", *sum((["--set", s] for s in sets), [])]) == 0
    assert "trained mean_pool" in capsys.readouterr().out
    fast = [
        "eval.closed_loop.episodes=1",
        "eval.closed_loop.max_control_steps=2",
        "eval.closed_loop.num_samples=3",
        "eval.closed_loop.scenarios=[door_obstacle]",
        "eval.closed_loop.max_new_tokens=5",
        "eval.closed_loop.baselines=false",
    ]
    res = evaluate_closed_loop(
        str(tmp_path / "run" / "policy"), tmp_path / "eval", overrides=fast, modes=["given"], show_progress=False
    )
    assert res["model"] == "Mean pooling"
    compare_runs([str(tmp_path / "eval")], tmp_path / "compare")
    assert "Mean pooling" in (tmp_path / "compare" / "compare.md").read_text()
    with pytest.raises(ConfigError, match=r"policy.registered.mean_pool: .*unexpected keyword"):
        load_config("tiny", ["policy.interface=mean_pool", "policy.registered.mean_pool={width: 3}"])
