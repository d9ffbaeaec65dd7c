"""aqf.stats: intervals at the unit of independence, checked against independent computations and
against simulated clustered processes whose truth is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aqf import stats as S


def _clustered_process(rng, m: int, p: float, rho: float, mean_steps: int):
    """``m`` episodes, each with its own step success probability ~ Beta (mean ``p``, intra-class
    correlation ``rho``) and 1 + Poisson(mean_steps - 1) steps: the shape of closed-loop step rates."""
    a = p * (1 - rho) / rho
    b = (1 - p) * (1 - rho) / rho
    pe = rng.beta(a, b, size=m)
    n = 1 + rng.poisson(mean_steps - 1, size=m)
    k = rng.binomial(n, pe)
    return k, n


def test_cluster_interval_covers_the_truth_where_per_step_wilson_does_not():
    """Coverage of the true rate over 600 simulated studies of 64 episodes x ~20 correlated steps
    (ICC 0.3): the cluster bootstrap is within Monte Carlo error of 95%; per-step Wilson, which
    treats the ~1280 steps as independent, covers far less often."""
    rng = np.random.default_rng(12345)
    p, reps = 0.35, 600
    hit_cluster = hit_wilson = 0
    for r in range(reps):
        k, n = _clustered_process(rng, 64, p, 0.3, 20)
        # the truth of a pooled ratio estimator is the step-weighted rate: E[k]/E[n] = p here
        e = S.cluster_rate(k, n, "episodes", n_boot=1000, seed=r)
        hit_cluster += e.lo <= p <= e.hi
        lo, hi = S.wilson_interval(int(k.sum()), int(n.sum()))
        hit_wilson += lo <= p <= hi
        assert e.method == "cluster_bootstrap" and e.unit == "episodes" and e.units == 64
    se = math.sqrt(0.95 * 0.05 / reps)  # 0.0089
    cov_c, cov_w = hit_cluster / reps, hit_wilson / reps
    assert abs(cov_c - 0.95) < 3.5 * se, cov_c
    assert cov_w < 0.75, cov_w  # the interval the study used to report on steps


def test_cluster_interval_reduces_to_wilson_width_without_correlation():
    """With one trial per cluster the bootstrap is the ordinary binomial one: its width is close
    to Wilson's, and the design effect is about 1."""
    rng = np.random.default_rng(1)
    x = rng.random(400) < 0.3
    e = S.cluster_rate(x.astype(int), np.ones(400, int), "episodes", seed=0)
    lo, hi = S.wilson_interval(int(x.sum()), 400)
    assert e.value == pytest.approx(x.mean())
    assert (e.hi - e.lo) == pytest.approx(hi - lo, rel=0.1)
    assert e.design_effect == pytest.approx(1.0, abs=0.05)


def test_design_effect_matches_the_closed_form():
    """Equal cluster sizes: deff = 1 + (size - 1) * ICC where the clusters are all-or-nothing (ICC 1)."""
    k = np.array([10, 0, 10, 0, 0, 10, 10, 0] * 4)
    n = np.full(len(k), 10)
    # all-or-nothing clusters: the cluster variance of p_hat is that of m Bernoulli trials
    assert S.design_effect(k, n) == pytest.approx(10 * len(k) / (len(k) - 1), rel=1e-9)


def test_no_events_gives_the_cluster_level_bound_not_a_zero_width_interval():
    e = S.cluster_rate([0] * 128, [20] * 128, "episodes")
    assert e.value == 0 and e.lo == 0
    assert e.method == "wilson_clusters"
    assert e.hi == pytest.approx(S.wilson_interval(0, 128)[1])
    assert e.hi > S.wilson_interval(0, 128 * 20)[1]  # wider than per-step Wilson's


def test_stratified_resampling_keeps_each_stratum_whole():
    """Strata of very different rates: resampling within them gives a narrower interval than the
    unstratified bootstrap (the between-strata share of the design is fixed, not random)."""
    k = [0] * 32 + [20] * 32
    n = [20] * 64
    strata = ["a"] * 32 + ["b"] * 32
    strat = S.cluster_rate(k, n, "episodes", strata=strata)
    plain = S.cluster_rate(k, n, "episodes")
    assert strat.value == plain.value == 0.5
    assert strat.hi - strat.lo < 1e-12  # within each stratum the clusters are identical
    assert plain.hi - plain.lo > 0.1
    # a stratum of one cluster cannot be resampled: the strata are pooled rather than called certain
    lone = S.cluster_rate([0, 20, 20, 0], [20] * 4, "episodes", strata=["a", "b", "c", "c"])
    assert lone.hi - lone.lo > 0.1


def test_newcombe_matches_the_published_example():
    """Newcombe (1998), Table II example (method 10): 56/70 - 48/80 = 0.2000, 95% CI 0.0524 to 0.3339."""
    e = S.newcombe_difference(48, 80, 56, 70)
    assert e.value == pytest.approx(0.2)
    assert e.lo == pytest.approx(0.0524, abs=5e-4)
    assert e.hi == pytest.approx(0.3339, abs=5e-4)


def test_welch_difference_matches_scipy():
    from scipy import stats as sps

    a, b = [0.31, 0.35, 0.29], [0.42, 0.37, 0.45]
    e = S.welch_difference(a, b)
    res = sps.ttest_ind(b, a, equal_var=False)
    ci = res.confidence_interval(0.95)
    assert e.value == pytest.approx(np.mean(b) - np.mean(a))
    assert (e.lo, e.hi) == pytest.approx((ci.low, ci.high))
    assert e.unit == "seeds" and e.method == "welch_t"


def test_seed_interval_is_student_t():
    e = S.seed_interval([0.1, 0.2, 0.3])
    assert e.value == pytest.approx(0.2)
    assert e.hi - e.value == pytest.approx(4.302652729911275 * 0.1 / math.sqrt(3))
    one = S.seed_interval([0.4])
    assert not one.has_interval and one.units == 1


def test_cluster_difference_separates_a_real_difference_only():
    rng = np.random.default_rng(7)
    ka, na = _clustered_process(rng, 128, 0.30, 0.3, 20)
    kb, nb = _clustered_process(rng, 128, 0.45, 0.3, 20)
    d = S.cluster_difference(list(zip(ka, na)), list(zip(kb, nb)), "episodes")
    assert d.lo > 0 and S.verdict(d, "higher") == S.REPRODUCED and S.verdict(d, "lower") == S.OPPOSITE
    kc, nc = _clustered_process(rng, 128, 0.30, 0.3, 20)
    same = S.cluster_difference(list(zip(ka, na)), list(zip(kc, nc)), "episodes")
    assert same.lo < 0 < same.hi and S.verdict(same, "higher") == S.NOT_SEPARATED


def test_cluster_difference_covers_zero_at_the_nominal_rate_under_the_null():
    rng = np.random.default_rng(99)
    reps, miss = 300, 0
    for r in range(reps):
        ka, na = _clustered_process(rng, 64, 0.3, 0.3, 20)
        kb, nb = _clustered_process(rng, 64, 0.3, 0.3, 20)
        d = S.cluster_difference(list(zip(ka, na)), list(zip(kb, nb)), "episodes", n_boot=800, seed=r)
        miss += S.separated(d)
    assert miss / reps < 0.05 + 3.5 * math.sqrt(0.05 * 0.95 / reps)


def test_row_bootstrap_paired_difference():
    rng = np.random.default_rng(3)
    x = rng.normal(size=200)
    y = x + 0.3 + 0.1 * rng.normal(size=200)  # strongly paired: the paired difference is sharp
    va, ra = S.row_bootstrap(lambda i: x[i].mean(), 200, seed=0)
    vb, rb = S.row_bootstrap(lambda i: y[i].mean(), 200, seed=0)
    d = S.from_replicates(vb - va, rb - ra, "rows", 200)
    assert d.lo > 0.25 and d.hi < 0.35
    single = S.from_replicates(va, ra, "rows", 200)
    assert single.hi - single.lo > d.hi - d.lo  # the pairing removes the shared noise


def test_verdict_labels_and_bad_input():
    assert S.verdict(None, "higher") == S.NOT_MEASURED
    assert S.verdict({"value": 0.01, "lo": -0.02, "hi": 0.04}, "higher") == S.NOT_SEPARATED
    assert S.verdict({"value": -0.01, "lo": -0.02, "hi": 0.04}, "higher") == S.NOT_SEPARATED
    assert S.verdict({"value": -0.1, "lo": -0.2, "hi": -0.01}, "lower") == S.REPRODUCED
    assert S.verdict({"value": 0.1, "lo": 0.01, "hi": 0.2}, "lower") == S.OPPOSITE
    assert set(S.VERDICTS) == {"reproduced", "opposite", "not separated", "not measured"}
    with pytest.raises(ValueError, match="better"):
        S.verdict({"value": 0.1, "lo": 0.01, "hi": 0.2}, "up")
    with pytest.raises(ValueError, match="unit"):
        S.Estimate(0.1, 0, 1, "wilson", "steps", 3)
    with pytest.raises(ValueError, match="0 <= k <= n"):
        S.cluster_rate([3], [2], "episodes")
    d = S.wilson_rate(3, 10).as_dict()
    assert d["interval_method"] == "wilson" and d["unit"] == "episodes" and d["k"] == 3
    assert S.from_dict(d) == S.wilson_rate(3, 10)
