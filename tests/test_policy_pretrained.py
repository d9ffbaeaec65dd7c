"""``NavVLA.save_pretrained`` / ``from_pretrained``, the model card, and ``aqf policy push`` up to the
upload (the Hub is not reachable here: the upload call itself is replaced and its arguments checked)."""

import json

import numpy as np
import pytest

from aqf.cli import main
from aqf.config import load_config
from aqf.errors import AQFError
from aqf.model.agent import PolicyAgent
from aqf.model.decision import Observation
from aqf.model.modeling_vla import NavVLA
from small import SERVE_FAST, SMALL_MODEL


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    cfg = load_config("tiny", SMALL_MODEL + SERVE_FAST)
    model = NavVLA.from_config(cfg.policy, cfg.backbone, cfg.train.policy.routing, cfg.seed).eval()
    out = model.save_pretrained(tmp_path_factory.mktemp("pretrained") / "policy", cfg, step=0)
    return model, cfg, out


def _samples(model, cfg, mode: str) -> np.ndarray:
    rgb = np.random.default_rng(0).integers(0, 255, (56, 56, 3), dtype=np.uint8)
    obs = Observation(rgb, "find the chair", seed=7, instruction="turn left" if mode == "given" else None)
    return PolicyAgent(model, cfg, "x", num_samples=3, max_new_tokens=5).act([obs])[0].samples


def test_from_pretrained_gives_bit_identical_samples(saved):
    model, cfg, out = saved
    loaded = NavVLA.from_pretrained(out)
    assert loaded.run_config == cfg and loaded.meta["interface"] == "action_qformer"
    for mode in ("given", "generated"):
        assert np.array_equal(_samples(model, cfg, mode), _samples(loaded, loaded.run_config, mode)), mode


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
