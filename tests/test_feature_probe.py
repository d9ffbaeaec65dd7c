"""``aqf probe interface``: cached parse_pack features equal the policy's own, the probe grid trains
and scores every (interface, layer), reuses its cache, reproduces itself, and refuses bad input."""

import json

import pytest
import torch

from aqf.cli import main
from aqf.config import load_config
from aqf.data.generate import generate_split
from small import SMALL_DATA, SMALL_MODEL, save_small_policy


@pytest.fixture(scope="module")
def probe_inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    cfg = load_config("tiny", SMALL_DATA)
    generate_split("train", 3, root / "train", cfg, workers=1, show_progress=False)
    generate_split("val", 2, root / "val", cfg, workers=1, show_progress=False)
    policy = save_small_policy(root / "run" / "policy", [])
    return root, policy


def _args(root, policy, out, *extra):
    return [
        "probe",
        "interface",
        "--backbone",
        str(policy / "backbone"),
        "--data",
        str(root / "train"),
        "--val",
        str(root / "val"),
        "--out",
        str(out),
        "--quiet",
        *sum((["--set", s] for s in SMALL_MODEL), []),
        *extra,
    ]


def test_probe_grid_scores_every_interface_and_layer_and_reuses_its_cache(probe_inputs, capsys):
    from aqf.data.store import load_dataset_dir
    from aqf.model.modeling_vla import load_policy
    from aqf.model.policy_data import PolicyCollator, PolicyDataset
    from aqf.model.sequence import SequenceBuilder
    from aqf.train.feature_probe import load_cache

    root, policy = probe_inputs
    out = root / "out"
    assert main(_args(root, policy, out, "--layers", "0,-1", "--steps", "3")) == 0
    printed = capsys.readouterr().out
    assert "| direct_fusion | 4 |" in printed and "| action_qformer | 0 |" in printed
    res = json.loads((out / "probe.json").read_text())
    assert [(r["interface"], r["hidden_layer"]) for r in res["runs"]] == [
        ("direct_fusion", 0),
        ("direct_fusion", 4),
        ("action_qformer", 0),
        ("action_qformer", 4),
    ]
    for r in res["runs"]:
        v = r["val"]
        assert r["steps"] == 3 and r["batch"] == 4 and v["rows_with_motion"] > 0
        assert 0.0 <= v["direction_agreement"] <= 1.0 and 0.0 <= v["majority_direction_baseline_agreement"] <= 1.0
        assert v["ade_m"] > 0 and v["mean_chunk_baseline_ade_m"] > 0
    # the cached features are what the policy's own parse_pack hands its interface at that layer
    table, _ = load_dataset_dir(root / "val")
    rows = len(table)
    from safetensors import safe_open

    with safe_open(str(out / "cache" / "val.safetensors"), framework="pt") as f:
        meta = json.loads(f.metadata()["meta"])
    cache = load_cache(out / "cache" / "val.safetensors", meta)
    assert len(cache) == rows and sorted(cache.latent) == [0, 4]
    # batches over chosen rows hand out those rows, in that order, with their classes
    picked = [rows - 1, 0]
    (p, acts, amask, cls), *rest = list(cache.batches(0, 16, picked))
    assert not rest and torch.equal(acts, cache.actions[picked]) and torch.equal(amask, cache.action_mask[picked])
    assert cls == [cache.classes[i] for i in picked] and len(p.instruction) == 2
    assert sum(len(b[1]) for b in cache.batches(0, 2)) == rows  # default: every row
    model = load_policy(policy).model
    builder = SequenceBuilder(model.processor, model.backbone_cfg)
    batch = PolicyCollator(builder)([PolicyDataset(table, builder)[i] for i in range(2)])
    pack = model.encode(batch)
    n_layers = model.backbone.config.text_config.num_hidden_layers
    layer = model.backbone_cfg.hidden_layer % (n_layers + 1)  # the tiny preset's 0 (-1 would be 4)
    got = cache.pack([0, 1], layer)
    for b in range(2):
        n = int(pack.instruction_mask[b].sum())
        assert torch.allclose(got.instruction[b, :n], pack.instruction[b, :n], atol=1e-5)
        assert int(got.instruction_mask[b].sum()) == n
        assert torch.allclose(got.image_tokens[b], pack.image_tokens[b][pack.image_mask[b]], atol=1e-5)
        assert torch.allclose(got.image_latent[b], pack.image_latent[b][pack.image_mask[b]], atol=1e-5)
    # training draws its batches from the rows it is given (all by default)
    from aqf.errors import AQFError
    from aqf.train.feature_probe import train_on_cache

    tp = load_config("tiny", SMALL_MODEL).train.policy
    drawn, branch = [], model.action_branch
    model.action_branch = lambda *a: drawn.append(a[-1].tolist()) or branch(*a)
    fit = train_on_cache(model, cache, 0, 2, 4, 1e-3, 0, tp, show_progress=False, rows=[rows - 1])
    assert drawn == [[rows - 1], [rows - 1]] and fit["loss_last_50"] > 0
    drawn.clear()
    train_on_cache(model, cache, 0, 1, 4, 1e-3, 0, tp, show_progress=False)
    assert len(drawn[0]) == min(4, rows) and len(set(drawn[0])) == len(drawn[0])
    with pytest.raises(AQFError, match="no rows"):
        train_on_cache(model, cache, 0, 1, 4, 1e-3, 0, tp, show_progress=False, rows=[])
    model.action_branch = branch
    # the frames' token grids travel with the cache (the tiny preset's interfaces encode positions)
    assert pack.image_grid is not None and torch.equal(got.image_grid, pack.image_grid)
    assert all(r["image_position"] == "sincos_2d" for r in res["runs"])
    assert "By label template" in (out / "probe.md").read_text()
    # a rerun reuses the cache and reproduces every number
    stamp = (out / "cache" / "train.safetensors").stat().st_mtime_ns
    assert main(_args(root, policy, out, "--layers", "0,-1", "--steps", "3")) == 0
    assert (out / "cache" / "train.safetensors").stat().st_mtime_ns == stamp
    again = json.loads((out / "probe.json").read_text())
    assert [r["val"] for r in again["runs"]] == [r["val"] for r in res["runs"]]
    # another layer set is another cache (rebuilt, not misread)
    assert main(_args(root, policy, out, "--layers", "2", "--steps", "2", "--interfaces", "action_qformer")) == 0
    assert [r["hidden_layer"] for r in json.loads((out / "probe.json").read_text())["runs"]] == [2]


def test_probe_bad_input(probe_inputs, tmp_path, capsys):
    root, policy = probe_inputs
    assert main(_args(root, policy, tmp_path / "o", "--layers", "9", "--steps", "1")) == 2
    assert "backbone.hidden_layer = 9 does not exist" in capsys.readouterr().err
    assert main(_args(root, policy, tmp_path / "o", "--interfaces", "qformer", "--steps", "1")) == 2
    assert "unknown interface 'qformer'" in capsys.readouterr().err
    no_backbone = [a if a != str(policy / "backbone") else "tiny" for a in _args(root, policy, tmp_path / "o")]
    assert main(no_backbone + ["--steps", "1"]) == 2
    assert "needs a pretrained backbone folder" in capsys.readouterr().err
    # a damaged cache is named, not silently retrained on or overwritten
    out = tmp_path / "c"
    assert main(_args(root, policy, out, "--steps", "1", "--interfaces", "direct_fusion")) == 0
    (out / "cache" / "val.safetensors").write_bytes(b"not a safetensors file")
    assert main(_args(root, policy, out, "--steps", "1", "--interfaces", "direct_fusion")) == 2
    assert "cannot be read" in capsys.readouterr().err
