"""Mechanistic measures against hand-built tensors with known answers, token groups, and a smoke
test of ``aqf analyze`` on two tiny checkpoints (every table and plot), with its bad-input errors."""

import json
import math

import numpy as np
import pytest
import torch

from aqf.analysis import measures as M
from aqf.analysis.extract import phrase_span, token_group
from aqf.cli import main
from aqf.config import load_config
from small import SMALL_DATA, SMALL_MODEL


def test_fisher_score_of_known_gaussian_classes():
    rng = np.random.default_rng(0)
    d, sigma, delta = 8, 0.5, 2.0
    a = rng.normal(0, sigma, (20000, d))
    b = rng.normal(0, sigma, (20000, d))
    b[:, 0] += delta
    # ||mu_a - mu_b||^2 / (tr S_a + tr S_b) = delta^2 / (2 d sigma^2)
    assert M.fisher_score(a, b) == pytest.approx(delta**2 / (2 * d * sigma**2), rel=0.03)
    assert M.fisher_score(a, a + 0.0) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError):
        M.fisher_score(a[:1], b)


def test_mean_cosine():
    a = np.array([[1.0, 0.0], [3.0, 0.0]])
    b = np.array([[0.0, 2.0], [0.0, 4.0]])
    assert M.mean_cosine(a, b) == pytest.approx(0.0)
    assert M.mean_cosine(a, 5 * a) == pytest.approx(1.0)
    assert M.mean_cosine(a, -a) == pytest.approx(-1.0)


def test_centred_cosine_reads_opposite_and_shared_offsets_from_the_neutral_rows():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(20, 6)) + 10.0  # a large offset common to every class
    e = np.eye(6)[0]
    left, right = ref + e, ref - e
    assert M.mean_cosine(left, right) > 0.99  # the uncentred cosine sees the shared offset only
    assert M.centred_cosine(left, right, ref) == pytest.approx(-1.0)
    assert M.centred_cosine(left, left + 0.0, ref) == pytest.approx(1.0)
    assert M.centred_cosine(ref + e, ref + np.eye(6)[1], ref) == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(M.centred_cosine(left, right, ref[:0]))


def test_probe_accuracy_separates_separable_classes_and_sits_at_chance_otherwise():
    rng = np.random.default_rng(1)
    shift = np.r_[3.0, np.zeros(19)]
    a, b = rng.normal(size=(40, 20)) + shift, rng.normal(size=(40, 20)) - shift
    res = M.probe_accuracy(a, b, folds=5, seed=0)
    assert res["accuracy"] > 0.95 and res == {"accuracy": res["accuracy"], "folds": 5, "rows": 80}
    same = [
        M.probe_accuracy(rng.normal(size=(40, 20)), rng.normal(size=(40, 20)), seed=s)["accuracy"] for s in range(6)
    ]
    assert 0.35 < np.mean(same) < 0.65  # no signal: chance, not a fit to the training folds
    assert M.probe_accuracy(a, b, seed=3) == M.probe_accuracy(a, b, seed=3)  # the folds come from the seed
    assert M.probe_accuracy(a[:3], b, folds=5)["folds"] == 3  # never more folds than rows of a class
    # a constant feature (zero spread) is harmless
    assert M.probe_accuracy(np.c_[a, np.ones(40)], np.c_[b, np.ones(40)])["accuracy"] > 0.95
    with pytest.raises(ValueError, match=">= 2 samples per class"):
        M.probe_accuracy(a[:1], b)
    sep = M.left_right_separation(a, b, rng.normal(size=(10, 20)))
    assert set(sep) == {"fisher", "cosine", "centred_cosine", "probe_accuracy"} and sep["centred_cosine"] < -0.5


def test_token_drift_measures():
    rng = np.random.default_rng(1)
    h = rng.normal(size=(6, 16))
    assert np.all(M.drift_energy(h, h) == 0) and np.all(M.active_dim_fraction(h, h) == 0)
    assert np.allclose(M.cosine_distance(h, h), 0) and np.allclose(M.l2_distance(h, h), 0)
    e = np.eye(4)
    assert np.allclose(M.cosine_distance(e[:2], e[2:]), 1.0)  # orthogonal -> distance 1
    assert np.allclose(M.cosine_distance(e[:2], -e[:2]), 2.0)
    # one token moved by 3 in 2 of its 16 dimensions
    h2 = h.copy()
    h2[0, :2] += 3.0
    assert M.drift_energy(h2, h)[0] == pytest.approx(18 / 16)
    assert M.active_dim_fraction(h2, h)[0] == pytest.approx(2 / 16) and M.active_dim_fraction(h2, h)[1] == 0
    assert M.l2_distance(h2, h)[0] == pytest.approx(math.sqrt(18))
    frac = M.dim_active_token_fraction(h2, h)
    assert frac[0] == pytest.approx(1 / 6) and frac[5] == 0


def test_subspace_stats_of_rank_k_drift():
    rng = np.random.default_rng(2)
    for k in (1, 3, 6):
        basis = np.linalg.qr(rng.normal(size=(64, k)))[0].T  # k orthonormal directions
        coef = rng.choice([-1.0, 1.0], size=(400, k))  # equal power in each
        s = M.subspace_stats(coef @ basis)
        assert s["effective_rank"] == pytest.approx(k, rel=0.08)
        assert s["top5_share"] == pytest.approx(min(1.0, 5 / k), abs=0.05)
        assert s["tail20_share"] == pytest.approx(0.0, abs=1e-9)
        assert s["mean_square"] == pytest.approx(k, rel=1e-6)
    iso = M.subspace_stats(rng.normal(size=(5000, 40)))
    assert iso["effective_rank"] > 35 and iso["tail20_share"] == pytest.approx(0.5, abs=0.05)
    assert M.subspace_stats(np.zeros((5, 4)))["effective_rank"] == 0.0


def test_group_shares():
    s = M.group_shares(
        [1.0, 3.0, 0.0, 4.0], ["boundary", "control", "other", "control"], ["boundary", "control", "spatial", "other"]
    )
    assert s == {"boundary": 0.125, "control": 0.875, "spatial": 0.0, "other": 0.0}


def test_attention_stability_with_known_overlap():
    grid = (4, 5)
    r = np.zeros(20)
    r[[0, 1]] = 0.5  # top 10% = 2 tokens: 0 and 1
    same = M.attention_stability(r, r, grid)
    assert same["reference_region_mass"] == 1.0 and same["topk_iou"] == 1.0 and same["recall"] == 1.0
    assert same["centre_shift"] == pytest.approx(0.0) and same["correlation"] == pytest.approx(1.0)
    p = np.zeros(20)
    p[[1, 2]] = 0.5  # overlaps in token 1
    m = M.attention_stability(p, r, grid)
    assert m["reference_region_mass"] == pytest.approx(0.5) and m["non_reference_mass"] == pytest.approx(0.5)
    assert m["topk_iou"] == pytest.approx(1 / 3) and m["recall"] == pytest.approx(0.5)
    assert m["centre_shift"] == pytest.approx(1.0)  # centre moved one patch right
    far = np.zeros(20)
    far[[18, 19]] = 0.5
    f = M.attention_stability(far, r, grid)
    assert f["reference_region_mass"] == 0 and f["topk_iou"] == 0 and f["centre_shift"] > 3
    with pytest.raises(ValueError):
        M.attention_stability(p, r, (3, 3))


def test_token_groups_and_phrase_span():
    assert token_group("<|instr_start|>", boundary=True) == "boundary"
    assert token_group(" turn") == "control" and token_group(" left") == "spatial"
    assert token_group(" the") == "other" and token_group(" fridge") == "other"
    words = ["<|instr_start|>", "move", " towards", " the", " potted", " plant", "<|instr_end|>"]
    assert phrase_span(words, "move towards the potted plant") == [4, 5]
    assert phrase_span(["turn", " left"], "turn left") == []


# --------------------------------------------------------------------------- aqf analyze
@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """Two architecture-matched small policies (reference and a perturbed full update) and a small split."""
    from aqf.data.generate import generate_split
    from aqf.model.checkpoint import save_policy
    from aqf.model.modeling_vla import NavVLA

    root = tmp_path_factory.mktemp("analysis")
    cfg = load_config("tiny", SMALL_MODEL)
    runs = {}
    for routing in ("action_update_blocked", "full_update"):
        model = NavVLA.from_config(cfg.policy, cfg.backbone, cfg.train.policy.routing, cfg.seed).eval()
        model.routing = type(model.routing).from_name(routing)
        if routing == "full_update":  # stands in for training: rewrite the backbone a little
            g = torch.Generator().manual_seed(5)  # (its layers and, read at the tiny preset's
            with torch.no_grad():  # hidden layer 0, its token embeddings)
                for n, p in model.backbone.named_parameters():
                    if "layers" in n or "embed_tokens" in n:
                        p.add_(0.02 * torch.randn(p.shape, generator=g))
        save_policy(model, root / routing / "policy", cfg, step=4)
        save_policy(model, root / routing / "checkpoints" / "checkpoint-2", cfg, step=2)
        (root / routing / "metrics.json").write_text(
            json.dumps(
                {
                    "log_history": [
                        {"step": s, "grad_norm/backbone_action": 0.0 if routing == "action_update_blocked" else 0.1 * s}
                        for s in (1, 2, 3, 4)
                    ]
                }
            )
        )
        runs[routing] = root / routing
    data = root / "data"
    generate_split("shifted", 4, data, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    return runs, data, root


def test_analyze_writes_every_table_and_plot(tiny_runs, capsys):
    runs, data, root = tiny_runs
    out = root / "out"
    args = [
        "analyze",
        "--run",
        str(runs["action_update_blocked"]),
        "--run",
        str(runs["full_update"]),
        "--data",
        str(data),
        "--out",
        str(out),
        "--no-progress",
        "--set",
        "analysis.max_per_class=6",
        "--set",
        "analysis.attention_rows=4",
        "--set",
        "analysis.num_samples=2",
    ] + sum((["--set", s] for s in SMALL_MODEL), [])
    assert main(args) == 0
    assert "Fisher Action Repr." in capsys.readouterr().out
    res = json.loads((out / "analysis.json").read_text())
    ref, full = "action_qformer/action_update_blocked", "action_qformer/full_update"
    for k in (ref, full):
        assert set(res["distinction"][k]) == {"action", "action_repr", "instr_repr", "img_repr"}
        for lv, d in res["distinction"][k].items():
            assert set(d) == {"fisher", "cosine", "centred_cosine", "probe_accuracy"}, lv
            assert 0.0 <= d["probe_accuracy"] <= 1.0 and -1.0 <= d["centred_cosine"] <= 1.0
        assert [s["step"] for s in res["over_training"][k]] == [2]
        assert len(res["grad_norm"][k]) == 4
    rw = res["rewriting"][full]
    assert rw["drift_energy_mean"] > 0 and 0 < rw["active_dim_fraction_mean"] <= 1
    assert sum(rw["group_shares"].values()) == pytest.approx(1.0)
    assert rw["subspace"]["effective_rank"] > 1
    assert ref not in res["rewriting"]
    assert res["runs"][ref]["eager_max_abs_diff"] < 1e-3  # eager attention = the default outputs
    # the claims' measures with a bootstrap interval over the held-out rows, and their baselines
    est = res["estimates"]["runs"]["action_qformer"]
    assert est["action_repr_cosine"]["value"] == pytest.approx(res["distinction"][full]["action_repr"]["cosine"])
    assert est["effective_rank"]["value"] == pytest.approx(rw["subspace"]["effective_rank"])
    assert est["boundary_share"]["value"] == pytest.approx(rw["group_shares"]["boundary"])
    for m in est.values():
        assert m["unit"] == "rows" and m["units"] == res["rows"]["left"] + res["rows"]["right"]
        assert m["lo"] <= m["hi"]
    base = res["estimates"]["baselines"]["action_qformer"]
    assert 0 < base["boundary_share"]["uniform"] < 1
    assert base["effective_rank"]["numerical_rank"] >= 1 and base["effective_rank"]["isotropic"] > 1
    md = (out / "analysis.md").read_text()
    for title in (
        "Left-right distinction",
        "gradient norm",
        "Token rewriting",
        "Rewriting subspace",
        "Rewrite share by token group",
        "attention stability",
    ):
        assert title in md
    figs = {p.name for p in (out / "figures").iterdir()}
    assert {
        "distinction_bars.png",
        "grad_norm_and_training.png",
        "drift_scatter_cdf_spectrum.png",
        "rewrite_share_and_dims.png",
    } <= figs
    assert res["rows"]["attention"] > 0 and res["attention"][full]["rows"] == res["rows"]["attention"]
    assert 0 <= res["attention"][full]["mean"]["reference_region_mass"] <= 1
    assert {
        "attention_stability.png",
        "attention_heads_action_qformer.png",
        "attention_overlay_action_qformer_0.png",
        "control_spatial_token_rewriting.png",
    } <= figs
    assert "distinction,action_qformer,full_update" in (out / "analysis.csv").read_text()
    assert "action_repr_probe_accuracy" in (out / "analysis.csv").read_text()
    assert res["rows"]["neutral"] > 0 and "centred cos Action Repr." in md and "probe Action Repr." in md


def test_analyze_bad_input(tiny_runs, tmp_path, capsys):
    from aqf.model.checkpoint import save_policy
    from aqf.model.modeling_vla import NavVLA

    runs, data, root = tiny_runs
    base = ["analyze", "--data", str(data), "--out", str(tmp_path / "o"), "--no-progress"]
    assert main(base + ["--run", str(runs["full_update"])]) == 2
    assert "no action_update_blocked reference run" in capsys.readouterr().err
    other = load_config("tiny", SMALL_MODEL + ["policy.action_qformer.num_queries=2"])
    m = NavVLA.from_config(other.policy, other.backbone, other.train.policy.routing, other.seed).eval()
    m.routing = type(m.routing).from_name("full_update")
    save_policy(m, tmp_path / "other" / "policy", other)
    assert main(base + ["--run", str(runs["action_update_blocked"]), "--run", str(tmp_path / "other")]) == 2
    assert "different architectures" in capsys.readouterr().err
    assert main(base + ["--run", str(tmp_path)]) == 2
    assert "not a policy checkpoint" in capsys.readouterr().err
    # a split without explicit left / right instructions
    from aqf.analysis.analyze import select_rows
    from aqf.errors import AQFError

    with pytest.raises(AQFError, match="explicit-left"):
        select_rows(
            [{"template": "move_forward", "direction": "straight", "instruction": "move forward"}] * 3,
            load_config("tiny").analysis,
        )


def test_open_loop_report_holds_the_left_right_separation(tiny_runs):
    from aqf.data.store import load_dataset_dir
    from aqf.eval.open_loop import evaluate_open_loop, left_right_separation_report, separation_class
    from aqf.model.modeling_vla import load_policy
    from aqf.model.sequence import SequenceBuilder

    runs, data, _ = tiny_runs
    table, _ = load_dataset_dir(data)
    model = load_policy(runs["full_update"] / "policy").model
    builder = SequenceBuilder(model.processor, model.backbone_cfg)
    ol = evaluate_open_loop(model, builder, table, rows=len(table), seed=0)
    classes = [separation_class(table[i]) for i in range(len(table))]
    counts = {k: classes.count(k) for k in ("left", "right", "neutral")}
    assert min(counts["left"], counts["right"]) >= 2, counts  # the split must exercise the report
    lr = ol["left_right"]
    assert lr["rows"] == counts
    for lv in ("action", "action_repr", "instr_repr", "img_repr"):
        assert set(lr[lv]) == {"fisher", "cosine", "centred_cosine", "probe_accuracy"}, lv
        assert 0.0 <= lr[lv]["probe_accuracy"] <= 1.0 and -1.0 <= lr[lv]["cosine"] <= 1.0
    # the open-loop numbers themselves are what they were without the report (same draws)
    again = evaluate_open_loop(model, builder, table, rows=len(table), seed=0)
    assert again["ade_m"] == ol["ade_m"] and again["left_right"] == lr
    # fewer than two rows on a side: no report rather than a number from one sample
    x = np.zeros((3, 4))
    assert left_right_separation_report({"action": x}, ["left", "right", "neutral"], 0) == {}
    assert separation_class({"template": "turn", "direction": "left"}) == "left"
    assert separation_class({"template": "move_forward", "direction": "straight"}) == "neutral"
    assert separation_class({"template": "move_towards", "direction": "left"}) is None
