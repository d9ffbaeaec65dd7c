"""``NavVLA.save_pretrained`` / ``from_pretrained``, the model card, and ``aqf policy push`` up to the
upload (the Hub is not reachable here: the upload call itself is replaced and its arguments checked)."""

import json
from pathlib import Path

import numpy as np
import pytest

from aqf.cli import main
from aqf.config import load_config
from aqf.errors import AQFError
from aqf.model.agent import PolicyAgent
from aqf.model.decision import Observation
from aqf.model.modeling_vla import NavVLA
from aqf.typed_config import to_dict
from small import SERVE_FAST, SMALL_MODEL


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    cfg = load_config("tiny", SMALL_MODEL + SERVE_FAST)
    model = NavVLA.from_config(cfg.policy, cfg.backbone, cfg.train.policy.routing, cfg.seed).eval()
    out = model.save_pretrained(tmp_path_factory.mktemp("pretrained") / "policy", cfg, step=0)
    return model, cfg, out


def _samples(model, mode: str) -> np.ndarray:
    rgb = np.random.default_rng(0).integers(0, 255, (56, 56, 3), dtype=np.uint8)
    obs = Observation(rgb, "find the chair", seed=7, instruction="turn left" if mode == "given" else None)
    return PolicyAgent(model, "x", num_samples=3, max_new_tokens=5).act([obs])[0].samples


def test_from_pretrained_gives_bit_identical_samples(saved):
    model, cfg, out = saved
    loaded = NavVLA.from_pretrained(out)
    meta, tree = loaded.meta, json.loads(json.dumps(to_dict(cfg)))  # as JSON stores it (lists)
    assert meta["format_version"] == 2 and meta["interface"] == "action_qformer"
    # the folder keeps the model's sections and the provenance, not the evaluation's settings
    assert meta["model"] == {k: tree[k] for k in ("seed", "backbone", "policy")}
    assert {k: meta["provenance"][k] for k in ("preset", "sim", "data", "train")} == {
        k: tree[k] for k in ("preset", "sim", "data", "train")
    }
    assert "eval" not in json.dumps(sorted(meta)) and "eval" not in meta["provenance"]
    for mode in ("given", "generated"):
        assert np.array_equal(_samples(model, mode), _samples(loaded, mode)), mode
    # the policy's backbone keeps the sequence settings it was trained with; others are refused
    recorded = json.loads((out / "backbone" / "aqf_sequence.json").read_text())
    assert recorded["system_prompt"] == cfg.backbone.system_prompt
    with pytest.raises(AQFError, match="was trained with backbone.system_prompt"):
        NavVLA.from_pretrained(out, overrides=["backbone.system_prompt=something else"])


def test_a_format_1_folder_loads_and_migrates(tmp_path, capsys):
    """A policy folder written before format 2 (its metadata, ``fixtures/aqf_policy.format1.json``, was
    written by commit c23324d) loads with the same samples, evaluates under its preset's settings,
    and ``aqf policy migrate`` rewrites it, keeping the old file."""
    from aqf.config import AQFConfig
    from aqf.eval.evaluate import evaluation_config
    from aqf.model.checkpoint import read_policy_meta
    from aqf.typed_config import from_dict

    v1 = json.loads((Path(__file__).parent / "fixtures" / "aqf_policy.format1.json").read_text())
    assert v1["format_version"] == 1 and "config" in v1
    cfg = from_dict(AQFConfig, v1["config"])
    run = tmp_path / "run"
    model = NavVLA.from_config(cfg.policy, cfg.backbone, v1["routing"], cfg.seed).eval()
    for d in (run / "policy", run / "checkpoints" / "checkpoint-1"):
        model.save_pretrained(d, cfg, step=v1["step"])
        (d / "aqf_policy.json").write_text(json.dumps({**v1, "train_seconds": 1.5}))
    meta = read_policy_meta(run / "policy")
    assert meta["format_version"] == 2 and meta["model"] == {k: v1["config"][k] for k in ("seed", "backbone", "policy")}
    assert meta["provenance"]["upgraded_from_format"] == 1 and meta["provenance"]["train_seconds"] == 1.5
    assert meta["provenance"]["code_version"]["commit"] == v1["code_version"]["commit"]
    loaded = NavVLA.from_pretrained(run / "policy")
    for mode in ("given", "generated"):
        assert np.array_equal(_samples(model, mode), _samples(loaded, mode)), mode
    # the evaluation settings come from the preset it was trained with (tiny), plus its own world
    ev = evaluation_config(meta, None, ["eval.closed_loop.episodes=2"])
    tiny = load_config("tiny")
    assert ev.eval.probes == tiny.eval.probes and ev.eval.closed_loop.episodes == 2
    assert ev.sim == cfg.sim and ev.policy == cfg.policy and ev.seed == cfg.seed
    assert main(["policy", "migrate", str(run)]) == 0
    assert "2 of 2 policy folder(s) migrated" in capsys.readouterr().out
    for d in (run / "policy", run / "checkpoints" / "checkpoint-1"):
        assert json.loads((d / "aqf_policy.json").read_text())["format_version"] == 2
        assert json.loads((d / "aqf_policy.v1.json").read_text())["config"] == v1["config"]  # nothing lost
    assert np.array_equal(_samples(model, "given"), _samples(NavVLA.from_pretrained(run / "policy"), "given"))
    assert main(["policy", "migrate", str(run / "policy")]) == 0
    assert "0 of 1 policy folder(s) migrated" in capsys.readouterr().out
    assert main(["policy", "migrate", str(tmp_path / "nothing")]) == 2
    assert "holds no policy folder" in capsys.readouterr().err
    broken = {k: v for k, v in v1.items() if k != "config"}
    (run / "policy" / "aqf_policy.json").write_text(json.dumps(broken))
    with pytest.raises(AQFError, match=r"format version 1\) lacks 'config'"):
        read_policy_meta(run / "policy")


def test_the_model_card_names_the_policy_and_keeps_its_numbers(saved, tmp_path):
    import shutil

    from aqf.model.model_card import write_model_card

    _, _, out = saved
    card = (out / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: aqf") and "# Action QFormer navigation policy (full_update)" in card
    assert "Nothing measured yet" in card
    d = tmp_path / "policy"
    shutil.copytree(out, d)
    open_loop = {
        "rows": 4,
        "num_samples": 3,
        "ade_m": 0.5,
        "fde_m": 0.9,
        "direction_agreement": 0.75,
        "mean_chunk_baseline_ade_m": 0.6,
    }
    meta = json.loads((d / "aqf_policy.json").read_text())
    write_model_card(d, meta, open_loop=open_loop)
    rate = {"k": 3, "n": 4, "value": 0.75, "lo": 0.3, "hi": 0.95}
    write_model_card(
        d, meta, closed_loop={"domain": "shifted", "closed_loop": {"given": {"door_obstacle": {"success": rate}}}}
    )
    card = (d / "README.md").read_text()
    assert "ADE 0.500 m" in card and "direction agreement 75.0%" in card  # the open loop is kept
    assert "| door_obstacle | 3/4 (75.0%, 95% CI 30.0%-95.0%) |" in card
    # a folder written before cards existed (no README, no numbers) still loads and gets one
    for name in ("README.md", "open_loop.json", "closed_loop.json"):
        (d / name).unlink()
    assert NavVLA.from_pretrained(d).meta["step"] == 0
    assert main(["policy", "card", str(d)]) == 0 and (d / "README.md").is_file()


def test_from_pretrained_of_an_unknown_id_offline_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(AQFError, match="neither a policy folder nor a Hub repository id|not in the Hub cache"):
        NavVLA.from_pretrained("nobody/no-such-aqf-policy")


def test_push_checks_the_folder_then_uploads_it(saved, tmp_path, monkeypatch, capsys):
    import huggingface_hub

    _, _, out = saved
    calls = []
    monkeypatch.setattr(
        huggingface_hub.HfApi, "create_repo", lambda self, repo_id, **kw: calls.append(("create", repo_id, kw))
    )
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", lambda self, **kw: calls.append(("upload", kw)))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert main(["policy", "push", str(out), "--repo", "me/aqf-policy"]) == 2
    assert "HF_HUB_OFFLINE=0 aqf policy push" in capsys.readouterr().err and calls == []
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    assert main(["policy", "push", str(tmp_path), "--repo", "me/aqf-policy"]) == 2  # not a policy folder
    assert "is not a policy checkpoint" in capsys.readouterr().err and calls == []
    assert main(["policy", "push", str(out), "--repo", "me/aqf-policy", "--private"]) == 0
    assert calls[0] == ("create", "me/aqf-policy", {"repo_type": "model", "private": True, "exist_ok": True})
    upload = calls[1][1]
    assert upload["repo_id"] == "me/aqf-policy" and upload["folder_path"] == str(out)
    assert {"README.md", "aqf_policy.json", "action.safetensors", "backbone"} <= {p.name for p in out.iterdir()}
    assert json.loads((out / "aqf_policy.json").read_text())["format"] == "aqf-policy"
