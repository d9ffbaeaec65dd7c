"""Intervals at the unit of independence, and the verdict rule that reads them (pure NumPy/SciPy).

Every interval the project reports comes from here and names its **method** and its **unit**:

* ``wilson`` over **episodes**: a rate with one Bernoulli outcome per independent unit (task
  success). The Wilson score interval.
* ``cluster_bootstrap`` over **episodes** or **items**: a rate over correlated trials grouped in
  independent clusters (instruction direction over the ~20 control steps of an episode, probe
  correctness over the 8 samples of one image-instruction item). The estimate is the pooled ratio
  ``sum(k) / sum(n)``; the interval is the percentile interval of that ratio over clusters
  resampled with replacement (within strata, e.g. scenarios or probe families, when given and
  every stratum has two clusters or more). With
  no event at all (or only events) the bootstrap has no spread, so the interval is the Wilson
  interval of "0 of m clusters" instead (``wilson_clusters``): it cannot exclude a rate that
  concentrates in a cluster it has not seen. The Kish design effect of the ratio is reported
  beside it (1 = as good as independent trials).
* ``row_bootstrap`` over **rows**: a statistic of a set of held-out rows (the left-right cosine,
  the effective rank of the rewriting), rows resampled with replacement.
* ``student_t`` over **seeds**: the mean of per-seed values with its Student-t interval
  (two seeds or more).

A **difference** between two models (``b - a``) gets an interval by the same unit: Newcombe's
hybrid score interval for two Wilson rates, the bootstrap of the difference of the two ratios
(clusters of each model resampled independently, within strata) for clustered rates, the paired
row bootstrap when both statistics are computed on the same rows, Welch's t over seeds.

The verdict of a claim (:func:`verdict`) reads only the difference's interval: ``reproduced``
when it excludes zero on the paper's side, ``opposite`` when it excludes zero on the other side,
``not separated`` otherwise (any sign; the signed difference is reported as a number),
``not measured`` without two values.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np

Z95 = 1.959963984540054
LEVEL = 0.95
N_BOOT = 4000

UNITS = ("episodes", "items", "rows", "seeds")
METHODS = (
    "wilson",
    "wilson_clusters",
    "cluster_bootstrap",
    "row_bootstrap",
    "student_t",
    "newcombe",
    "welch_t",
    "none",
)

REPRODUCED = "reproduced"
OPPOSITE = "opposite"
NOT_SEPARATED = "not separated"
NOT_MEASURED = "not measured"
VERDICTS = (REPRODUCED, OPPOSITE, NOT_SEPARATED, NOT_MEASURED)

VERDICT_RULE = (
    "A claim's verdict reads the 95% interval of the difference AQF - DF, computed at the unit of "
    "independence of its measure (episodes, probe items, rows, or seeds when there are two or more): "
    "'reproduced' when the interval excludes zero on the paper's side, 'opposite' when it excludes "
    "zero on the other side, 'not separated' when it contains zero (whatever the sign of the point "
    "difference, which is shown as a number), 'not measured' when either value is missing."
)

METHOD_TITLES = {
    "wilson": "Wilson score interval",
    "wilson_clusters": "Wilson interval of the clusters (no event, or only events)",
    "cluster_bootstrap": "cluster bootstrap (percentile)",
    "row_bootstrap": "row bootstrap (percentile)",
    "student_t": "Student-t across seeds",
    "newcombe": "Newcombe hybrid score interval",
    "welch_t": "Welch t across seeds",
    "none": "no interval",
}


@dataclass(frozen=True)
class Estimate:
    """A value with its 95% interval, the interval's ``method`` and ``unit``, and ``units`` (how
    many independent units it rests on). ``k`` / ``n``: the pooled counts of a rate (trials, not
    units); ``design_effect``: variance against independent trials (clustered rates only)."""

    value: float
    lo: float
    hi: float
    method: str
    unit: str
    units: int
    k: int | None = None
    n: int | None = None
    design_effect: float | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown interval method {self.method!r} (known: {', '.join(METHODS)})")
        if self.unit not in UNITS:
            raise ValueError(f"unknown interval unit {self.unit!r} (known: {', '.join(UNITS)})")

    @property
    def has_interval(self) -> bool:
        return not (math.isnan(self.lo) or math.isnan(self.hi))

    def as_dict(self) -> dict:
        d = asdict(self)
        d["interval_method"] = d.pop("method")
        return {k: v for k, v in d.items() if v is not None}


def from_dict(d: dict) -> Estimate:
    """The :class:`Estimate` of :meth:`Estimate.as_dict` (``rate`` is accepted for ``value``)."""
    return Estimate(
        value=float(d.get("value", d.get("rate", math.nan))),
        lo=float(d.get("lo", math.nan)),
        hi=float(d.get("hi", math.nan)),
        method=d.get("interval_method", "wilson"),
        unit=d.get("unit", "episodes"),
        units=int(d.get("units", d.get("n", 0))),
        k=d.get("k"),
        n=d.get("n"),
        design_effect=d.get("design_effect"),
    )


def _nan_estimate(unit: str, method: str = "none") -> Estimate:
    return Estimate(math.nan, math.nan, math.nan, method, unit, 0)


# --------------------------------------------------------------------------- one model
def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n; (nan, nan) when n = 0."""
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return math.nan, math.nan
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def wilson_rate(k: int, n: int, unit: str = "episodes") -> Estimate:
    """``k`` of ``n`` independent units (one outcome each)."""
    lo, hi = wilson_interval(int(k), int(n))
    return Estimate(k / n if n else math.nan, lo, hi, "wilson", unit, int(n), int(k), int(n))


def _clusters(k: Sequence[int], n: Sequence[int], strata: Sequence | None) -> tuple[np.ndarray, np.ndarray, list]:
    k = np.asarray(k, dtype=np.float64).reshape(-1)
    n = np.asarray(n, dtype=np.float64).reshape(-1)
    if k.shape != n.shape:
        raise ValueError(f"k and n must have one entry per cluster, got {k.size} and {n.size}")
    if np.any(k < 0) or np.any(k > n):
        raise ValueError("every cluster needs 0 <= k <= n")
    keep = n > 0  # a cluster without trials carries no information about the rate
    s = [None] * len(k) if strata is None else list(strata)
    if len(s) != len(k):
        raise ValueError(f"strata must have one entry per cluster, got {len(s)} for {len(k)}")
    idx = [np.flatnonzero(keep & np.asarray([x == v for x in s])) for v in dict.fromkeys(s)]
    idx = [i for i in idx if len(i)]
    if any(len(i) < 2 for i in idx):
        # a stratum of one cluster has nothing to resample: within-stratum resampling would call
        # its rate certain, so the strata are pooled instead
        idx = [np.flatnonzero(keep)] if keep.any() else []
    return k, n, idx


def _resampled_ratio(k: np.ndarray, n: np.ndarray, groups: list, n_boot: int, rng) -> np.ndarray:
    """(n_boot,) pooled ratios over clusters resampled within each stratum."""
    ks = np.zeros(n_boot)
    ns = np.zeros(n_boot)
    for g in groups:
        pick = g[rng.integers(0, len(g), size=(n_boot, len(g)))]
        ks += k[pick].sum(1)
        ns += n[pick].sum(1)
    return ks / ns


def design_effect(k: Sequence[int], n: Sequence[int]) -> float:
    """Kish design effect of the pooled ratio ``sum(k)/sum(n)`` over clusters: its linearised
    cluster variance over the variance of as many independent trials (NaN when undefined)."""
    k = np.asarray(k, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    m, total = len(k), n.sum()
    if m < 2 or total <= 0:
        return math.nan
    p = k.sum() / total
    if p <= 0 or p >= 1:
        return math.nan
    resid = k - p * n
    var_cluster = m / (m - 1) * (resid**2).sum() / total**2
    return float(var_cluster / (p * (1 - p) / total))


def cluster_rate(
    k: Sequence[int],
    n: Sequence[int],
    unit: str,
    strata: Sequence | None = None,
    n_boot: int = N_BOOT,
    seed: int = 0,
) -> Estimate:
    """The pooled rate ``sum(k) / sum(n)`` of clusters (``k[i]`` events of ``n[i]`` trials in
    cluster ``i``) with the cluster-bootstrap 95% interval (resampled within ``strata``)."""
    k_, n_, groups = _clusters(k, n, strata)
    m = sum(len(g) for g in groups)
    if m == 0:
        return Estimate(math.nan, math.nan, math.nan, "cluster_bootstrap", unit, 0, 0, 0)
    K, N = int(k_.sum()), int(n_.sum())
    value = K / N
    live = np.concatenate(groups)
    deff = design_effect(k_[live], n_[live])
    if K == 0 or K == N:  # no spread to resample: the Wilson bound on the clusters themselves
        lo, hi = wilson_interval(0 if K == 0 else m, m)
        return Estimate(value, lo, hi, "wilson_clusters", unit, m, K, N, None)
    if m == 1:
        return Estimate(value, math.nan, math.nan, "none", unit, m, K, N, None)
    boot = _resampled_ratio(k_, n_, groups, n_boot, np.random.default_rng(seed))
    a = (1.0 - LEVEL) / 2
    lo, hi = (float(x) for x in np.quantile(boot, [a, 1 - a]))
    return Estimate(value, lo, hi, "cluster_bootstrap", unit, m, K, N, None if math.isnan(deff) else deff)


def cluster_rate_of(
    records: Sequence[dict],
    cluster_key: Callable[[dict], object] | str,
    event: Callable[[dict], bool],
    unit: str,
    stratum_key: Callable[[dict], object] | str | None = None,
    **kw,
):
    """(:func:`cluster_rate`, the clusters ``[k, n]`` or ``[k, n, stratum]``) of per-trial
    ``records`` grouped by ``cluster_key`` (a record's field name, or a function of the record),
    ``event(record)`` the outcome, the clusters resampled within ``stratum_key``'s values (a field
    name or a function) when given; ``kw`` goes to :func:`cluster_rate`."""
    key = (lambda r: r[cluster_key]) if isinstance(cluster_key, str) else cluster_key
    stratum = (lambda r: r.get(stratum_key)) if isinstance(stratum_key, str) else stratum_key
    counts: dict = {}
    for r in records:
        c = counts.setdefault(key(r), [0, 0] + ([stratum(r)] if stratum else []))
        c[0] += bool(event(r))
        c[1] += 1
    vals = list(counts.values())
    est = cluster_rate(
        [v[0] for v in vals], [v[1] for v in vals], unit, strata=[v[2] for v in vals] if stratum else None, **kw
    )
    return est, vals


def seed_interval(values: Sequence[float]) -> Estimate:
    """Mean of per-seed values with the Student-t 95% interval (no interval for one seed)."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=np.float64)
    if len(v) == 0:
        return _nan_estimate("seeds", "student_t")
    m = float(v.mean())
    if len(v) < 2:
        return Estimate(m, math.nan, math.nan, "none", "seeds", 1)
    from scipy.stats import t

    h = float(t.ppf(0.5 + LEVEL / 2, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))
    return Estimate(m, m - h, m + h, "student_t", "seeds", int(len(v)))


def row_bootstrap(
    stat: Callable[[np.ndarray], float],
    n_rows: int,
    strata: Sequence | None = None,
    n_boot: int = 1000,
    seed: int = 0,
) -> tuple[float, np.ndarray]:
    """``stat(all rows)`` and its (n_boot,) bootstrap replicates; ``stat`` takes an index array of
    rows (resampled with replacement within ``strata``). Use :func:`from_replicates` for the
    interval, and the same replicates of two statistics for a paired difference."""
    idx = np.arange(n_rows)
    s = [None] * n_rows if strata is None else list(strata)
    groups = [idx[np.asarray([x == v for x in s])] for v in dict.fromkeys(s)]
    rng = np.random.default_rng(seed)
    reps = np.empty(n_boot)
    for b in range(n_boot):
        reps[b] = stat(np.concatenate([g[rng.integers(0, len(g), len(g))] for g in groups]))
    return float(stat(idx)), reps


def from_replicates(value: float, reps: np.ndarray, unit: str, units: int, method: str = "row_bootstrap") -> Estimate:
    """The percentile 95% interval of bootstrap replicates (NaN replicates are left out)."""
    r = np.asarray(reps, dtype=np.float64)
    r = r[np.isfinite(r)]
    if len(r) < 2 or math.isnan(value):
        return Estimate(value, math.nan, math.nan, "none", unit, units)
    a = (1.0 - LEVEL) / 2
    lo, hi = (float(x) for x in np.quantile(r, [a, 1 - a]))
    return Estimate(float(value), lo, hi, method, unit, units)


# --------------------------------------------------------------------------- differences b - a
def newcombe_difference(ka: int, na: int, kb: int, nb: int, unit: str = "episodes") -> Estimate:
    """``kb/nb - ka/na`` with Newcombe's hybrid score interval (method 10) from the two Wilson
    intervals."""
    if na == 0 or nb == 0:
        return _nan_estimate(unit, "newcombe")
    pa, pb = ka / na, kb / nb
    la, ua = wilson_interval(ka, na)
    lb, ub = wilson_interval(kb, nb)
    d = pb - pa
    lo = d - math.sqrt((pb - lb) ** 2 + (ua - pa) ** 2)
    hi = d + math.sqrt((ub - pb) ** 2 + (pa - la) ** 2)
    return Estimate(d, max(-1.0, lo), min(1.0, hi), "newcombe", unit, na + nb)


def cluster_difference(
    a: Sequence[Sequence],
    b: Sequence[Sequence],
    unit: str,
    n_boot: int = N_BOOT,
    seed: int = 0,
) -> Estimate:
    """``rate(b) - rate(a)`` of two models' clusters (each ``[k, n]`` or ``[k, n, stratum]``),
    with the percentile interval of the difference over clusters resampled independently for the
    two models (within strata). With no event in either model the difference is exactly 0 and
    :func:`cluster_rate`'s zero-event bound of the larger one is its interval."""

    def split(c):
        c = list(c)
        strata = [x[2] for x in c] if c and len(c[0]) > 2 else None
        return _clusters([x[0] for x in c], [x[1] for x in c], strata)

    ka, na, ga = split(a)
    kb, nb, gb = split(b)
    ma, mb = sum(map(len, ga)), sum(map(len, gb))
    if ma == 0 or mb == 0:
        return _nan_estimate(unit, "cluster_bootstrap")
    d = kb.sum() / nb.sum() - ka.sum() / na.sum()
    events = (ka.sum(), kb.sum())
    full = (na.sum(), nb.sum())
    if events == (0, 0) or events == full:  # both degenerate: bound by the clusters
        lo_a, hi_a = wilson_interval(0, ma)
        lo_b, hi_b = wilson_interval(0, mb)
        h = max(hi_a, hi_b)
        return Estimate(float(d), -h, h, "wilson_clusters", unit, ma + mb)
    rng = np.random.default_rng(seed)
    boot = _resampled_ratio(kb, nb, gb, n_boot, rng) - _resampled_ratio(ka, na, ga, n_boot, rng)
    a_ = (1.0 - LEVEL) / 2
    lo, hi = (float(x) for x in np.quantile(boot, [a_, 1 - a_]))
    return Estimate(float(d), lo, hi, "cluster_bootstrap", unit, ma + mb)


def welch_difference(a: Sequence[float], b: Sequence[float]) -> Estimate:
    """``mean(b) - mean(a)`` of per-seed values with Welch's t 95% interval (>= 2 seeds each)."""
    x = np.asarray([v for v in a if v is not None and not math.isnan(v)], dtype=np.float64)
    y = np.asarray([v for v in b if v is not None and not math.isnan(v)], dtype=np.float64)
    if len(x) == 0 or len(y) == 0:
        return _nan_estimate("seeds", "welch_t")
    d = float(y.mean() - x.mean())
    if len(x) < 2 or len(y) < 2:
        return Estimate(d, math.nan, math.nan, "none", "seeds", len(x) + len(y))
    from scipy.stats import t

    va, vb = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    se = math.sqrt(va + vb)
    if se == 0:
        return Estimate(d, d, d, "welch_t", "seeds", len(x) + len(y))
    dof = (va + vb) ** 2 / (va**2 / (len(x) - 1) + vb**2 / (len(y) - 1))
    h = float(t.ppf(0.5 + LEVEL / 2, dof) * se)
    return Estimate(d, d - h, d + h, "welch_t", "seeds", len(x) + len(y))


# --------------------------------------------------------------------------- verdicts
def separated(diff: Estimate | dict) -> bool:
    """Whether a difference's 95% interval excludes zero."""
    e = from_dict(diff) if isinstance(diff, dict) else diff
    return e.has_interval and (e.lo > 0 or e.hi < 0)


def verdict(diff: Estimate | dict | None, better: str) -> str:
    """:data:`VERDICT_RULE` for the difference AQF - DF of a claim whose paper sign is ``better``
    ("higher": AQF above DF; "lower": AQF below DF)."""
    if better not in ("higher", "lower"):
        raise ValueError(f"better must be 'higher' or 'lower', got {better!r}")
    if diff is None:
        return NOT_MEASURED
    e = from_dict(diff) if isinstance(diff, dict) else diff
    if math.isnan(e.value):
        return NOT_MEASURED
    if not separated(e):
        return NOT_SEPARATED
    paper_side = e.lo > 0 if better == "higher" else e.hi < 0
    return REPRODUCED if paper_side else OPPOSITE


__all__ = [
    "Estimate",
    "from_dict",
    "wilson_interval",
    "wilson_rate",
    "design_effect",
    "cluster_rate",
    "cluster_rate_of",
    "seed_interval",
    "row_bootstrap",
    "from_replicates",
    "newcombe_difference",
    "cluster_difference",
    "welch_difference",
    "separated",
    "verdict",
    "VERDICT_RULE",
    "VERDICTS",
    "METHOD_TITLES",
    "UNITS",
    "REPRODUCED",
    "OPPOSITE",
    "NOT_SEPARATED",
    "NOT_MEASURED",
]
