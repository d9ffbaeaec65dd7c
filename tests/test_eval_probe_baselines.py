"""The probes' trivial baselines: the chunk geometry, and their rates on real probe items with the
probes' own rules (an oracle that aims at the named object meets the rule; instruction-blind chunks
get the rates their geometry allows); the tables show them."""

import numpy as np
import pytest

from aqf.eval.configuration_eval import ProbeConfig
from aqf.eval.probe_baselines import BLIND, baseline_chunks, line_chunk, probe_baselines
from aqf.eval.probes import probe_items, probe_metrics, score_sample
from aqf.eval.tables import probe_baseline_table, results_csv, results_markdown


def test_line_chunk_geometry():
    c = line_chunk(np.pi / 2, 8, 0.25)
    assert c.shape == (8, 4)
    np.testing.assert_allclose(c[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(c[:, 1], 0.25 * np.arange(1, 9))  # left is +y
    np.testing.assert_allclose(c[:, 2:], np.tile([[0.0, 1.0]], (8, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.diff(line_chunk(0.3, 5, 0.2)[:, :2], axis=0), axis=1), 0.2)
    with pytest.raises(ValueError):
        line_chunk(0.0, 0, 0.25)


@pytest.fixture(scope="module")
def items():
    pcfg = ProbeConfig(views=2, scene_seeds=[0], domains=["train"])
    return pcfg, probe_items(pcfg)


def test_object_baselines_one_chunk_per_object_and_the_oracle_meets_the_rule(items):
    pcfg, its = items
    obj = [it for it in its if it.family == "object_grounding"]
    assert obj
    for it in obj:
        chunks = baseline_chunks(it, 8, 0.25)
        n_objects = sum(k.startswith("endpoint_") for k in it.scene.regions)
        assert len(chunks["random_object"]) == n_objects >= 3
        assert score_sample(it, chunks["aim_at_target"][0], pcfg)["correct"]
        # exactly one of the per-object chunks is the target's
        assert sum(score_sample(it, c, pcfg)["correct"] for c in chunks["random_object"]) == 1
    other = next(it for it in its if it.family == "directional_control")
    assert set(baseline_chunks(other, 8, 0.25)) == {"straight", "left", "right"}


def test_probe_baselines_rates(items):
    pcfg, its = items
    base = probe_baselines(its, pcfg)
    assert set(base) == {"directional_control", "object_grounding", "motion_templates"}
    dc, og, mt = (base[f] for f in ("directional_control", "object_grounding", "motion_templates"))
    # half of the directional instructions say left: a blind side chunk meets half, straight none
    assert dc["rates"]["left"]["value"] == pytest.approx(0.5) and dc["rates"]["straight"]["value"] == 0.0
    assert dc["best_blind"] in ("left", "right")
    # an object at random: one hit per item over all of its objects
    rnd = og["rates"]["random_object"]
    assert rnd["k"] == sum(it.family == "object_grounding" for it in its)
    assert og["rates"]["aim_at_target"]["value"] == 1.0
    assert og["best_blind"] in BLIND and og["best_blind"] != "aim_at_target"
    assert mt["rates"]["straight"]["value"] == pytest.approx(0.5)  # 2 of the 4 motion instructions go straight

    sample = {"family": "object_grounding", "domain": "train", "representative": True, "correct": True}
    res = {
        "model": "m",
        "probes": {**probe_metrics([{**sample, "collision": False, "quality": 1.0}]), "baselines": base},
    }
    table = probe_baseline_table([res])
    assert "at the named object (oracle)" in table and "| Object grounding | " in table
    assert "### Probe baselines" in results_markdown([{**res, "checkpoint": "c"}])
    assert "Baseline: aim_at_target,probes,given,object_grounding,correctness,1.0" in results_csv([res])
    assert probe_baseline_table([{"model": "m"}]) == ""
