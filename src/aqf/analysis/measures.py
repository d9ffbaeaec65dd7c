"""The mechanistic measures of paper §5 / Supplement C as pure functions of arrays.

Directional distinction (two classes of representations ``a`` (n, d) and ``b`` (m, d)):

* ``fisher_score``: ||mu_a - mu_b||^2 / (tr S_a + tr S_b), the multivariate (trace) Fisher ratio
  of between-class distance to within-class spread (S = the class's covariance, 1/n normalised);
* ``mean_cosine``: cosine similarity of the two class means (lower = clearer distinction), the
  paper's measure; uncentred, so a large offset common to both classes keeps it near 1;
* ``centred_cosine``: the cosine of the two class means after subtracting the mean of a neutral
  reference class ``ref`` (e.g. "move forward" rows): -1 when left and right move the representation
  in opposite directions away from straight, +1 when they move it the same way. (Centring on the two
  classes' own pooled mean would give exactly -1 for balanced classes, whatever the features.);
* ``probe_accuracy``: stratified k-fold cross-validated accuracy of an L2-regularised logistic
  regression on standardised features (chance 0.5 for balanced classes).

Token rewriting of hidden states ``h`` against the reference ``h_ref`` (both (N, d), same tokens):

* ``drift_energy``: (1/d) ||h - h_ref||^2 per token;
* ``active_dim_fraction``: per token, the share of dimensions with |h - h_ref| > tau * RMS(h_ref)
  (a relative threshold: fine-tuning moves every float a little);
* ``cosine_distance``: 1 - cos(h, h_ref) per token; ``l2_distance``: ||h - h_ref|| per token;
* ``subspace_stats`` of the drift matrix D = h - h_ref: mean square ||D_t||^2, effective rank
  exp(H(p)) with p the singular values normalised to sum 1 (Roy & Vetterli 2007), the variance
  share of the top 5 / top 10 directions and the share left outside the top 20 (tail@20), from
  the uncentred SVD (a common shift of all tokens is a rewriting direction too);
* ``group_shares``: each token group's share of the total drift energy;
* ``dim_active_token_fraction``: per hidden dimension, the share of tokens it rewrites.

Attention stability of a map ``p`` against the reference ``r`` (both over the N image tokens of a
(rows, cols) grid, each summing to 1): reference-region mass (p's mass on r's top 10%), its
complement (non-reference mass), centre shift (distance of the attention-weighted centres, in
patches), Pearson correlation, top-k IoU and recall with k = ceil(10% of N).
"""

from __future__ import annotations

import math

import numpy as np


def _2d(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    return a.reshape(len(a), -1)


# --------------------------------------------------------------------------- directional distinction
def fisher_score(a, b) -> float:
    a, b = _2d(a), _2d(b)
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"each class needs >= 2 samples, got {len(a)} and {len(b)}")
    between = float(((a.mean(0) - b.mean(0)) ** 2).sum())
    within = float(a.var(0).sum() + b.var(0).sum())
    return between / within if within > 0 else (math.inf if between > 0 else 0.0)


def mean_cosine(a, b) -> float:
    ma, mb = _2d(a).mean(0), _2d(b).mean(0)
    den = np.linalg.norm(ma) * np.linalg.norm(mb)
    return float(ma @ mb / den) if den > 0 else float("nan")


def centred_cosine(a, b, ref) -> float:
    """Cosine of ``mean(a) - mean(ref)`` and ``mean(b) - mean(ref)`` (NaN when ``ref`` is empty)."""
    if len(ref) == 0:
        return float("nan")
    m = _2d(ref).mean(0)
    ma, mb = _2d(a).mean(0) - m, _2d(b).mean(0) - m
    den = np.linalg.norm(ma) * np.linalg.norm(mb)
    return float(ma @ mb / den) if den > 0 else float("nan")


def _logistic_fit(x: np.ndarray, y: np.ndarray, l2: float, iters: int = 50) -> np.ndarray:
    """Weights (d + 1,) of an L2-regularised logistic regression (bias unpenalised), by Newton's
    method; ``x`` (n, d) standardised, ``y`` (n,) in {0, 1}."""
    xb = np.hstack([x, np.ones((len(x), 1))])
    w = np.zeros(xb.shape[1])
    pen = np.full(xb.shape[1], l2)
    pen[-1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(xb @ w, -30, 30)))
        grad = xb.T @ (p - y) + pen * w
        hess = (xb * (p * (1 - p))[:, None]).T @ xb + np.diag(pen + 1e-9)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


def probe_accuracy(a, b, folds: int = 5, seed: int = 0, l2: float = 1.0) -> dict:
    """Cross-validated left-vs-right linear-probe accuracy: ``a`` (n, d) and ``b`` (m, d) split into
    ``min(folds, n, m)`` stratified folds (by ``seed``); on each, the features are standardised with
    the training folds' statistics and a logistic regression with L2 weight ``l2`` (summed log-loss)
    is fitted. Returns the pooled held-out ``accuracy``, ``folds`` and ``rows``."""
    a, b = _2d(a), _2d(b)
    k = min(folds, len(a), len(b))
    if k < 2:
        raise ValueError(f"a cross-validated probe needs >= 2 samples per class, got {len(a)} and {len(b)}")
    x = np.vstack([a, b])
    y = np.concatenate([np.zeros(len(a)), np.ones(len(b))])
    rng = np.random.default_rng(seed)
    fold = np.empty(len(x), dtype=int)
    for cls in (0, 1):
        idx = np.flatnonzero(y == cls)
        fold[rng.permutation(idx)] = np.arange(len(idx)) % k
    correct = 0
    for f in range(k):
        tr, te = fold != f, fold == f
        mu, sd = x[tr].mean(0), x[tr].std(0)
        sd[sd < 1e-12] = 1.0
        w = _logistic_fit((x[tr] - mu) / sd, y[tr], l2)
        logit = ((x[te] - mu) / sd) @ w[:-1] + w[-1]
        correct += int(((logit > 0).astype(float) == y[te]).sum())
    return {"accuracy": correct / len(x), "folds": int(k), "rows": int(len(x))}


def left_right_separation(a, b, ref, seed: int = 0) -> dict:
    """Left (``a``) vs right (``b``) at one representation level: ``fisher``, ``cosine`` (the
    paper's uncentred class-mean cosine), ``centred_cosine`` (centred on the neutral rows ``ref``;
    NaN without them) and ``probe_accuracy`` (cross-validated linear probe, chance 0.5)."""
    return {
        "fisher": fisher_score(a, b),
        "cosine": mean_cosine(a, b),
        "centred_cosine": centred_cosine(a, b, ref),
        "probe_accuracy": probe_accuracy(a, b, seed=seed)["accuracy"],
    }


# --------------------------------------------------------------------------- token rewriting
def drift_energy(h, h_ref) -> np.ndarray:
    d = _2d(h) - _2d(h_ref)
    return (d**2).mean(1)


def active_dim_fraction(h, h_ref, tau: float = 0.1) -> np.ndarray:
    h, r = _2d(h), _2d(h_ref)
    rms = np.sqrt((r**2).mean(1, keepdims=True))
    return (np.abs(h - r) > tau * rms).mean(1)


def active_mask(h, h_ref, tau: float = 0.1) -> np.ndarray:
    h, r = _2d(h), _2d(h_ref)
    return np.abs(h - r) > tau * np.sqrt((r**2).mean(1, keepdims=True))


def dim_active_token_fraction(h, h_ref, tau: float = 0.1) -> np.ndarray:
    """(d,) the share of tokens each hidden dimension rewrites."""
    return active_mask(h, h_ref, tau).mean(0)


def cosine_distance(h, h_ref) -> np.ndarray:
    h, r = _2d(h), _2d(h_ref)
    den = np.linalg.norm(h, axis=1) * np.linalg.norm(r, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return 1.0 - np.where(den > 0, (h * r).sum(1) / den, 1.0)


def l2_distance(h, h_ref) -> np.ndarray:
    return np.linalg.norm(_2d(h) - _2d(h_ref), axis=1)


def subspace_stats(drift) -> dict:
    """Spectrum statistics of a drift matrix (N tokens, d) (see the module docstring)."""
    d = _2d(drift)
    s = np.linalg.svd(d, compute_uv=False) if d.size else np.zeros(0)
    power = s**2
    total = float(power.sum())
    out = {"mean_square": float((d**2).sum(1).mean()) if len(d) else 0.0, "tokens": int(len(d))}
    if total <= 0:
        return out | {
            "effective_rank": 0.0,
            "top5_share": float("nan"),
            "top10_share": float("nan"),
            "tail20_share": float("nan"),
            "spectrum": [],
        }
    p = s / s.sum()
    p = p[p > 0]
    share = np.cumsum(power) / total
    pick = lambda k: float(share[min(k, len(share)) - 1])  # noqa: E731
    return out | {
        "effective_rank": float(np.exp(-(p * np.log(p)).sum())),
        "top5_share": pick(5),
        "top10_share": pick(10),
        "tail20_share": float(1.0 - pick(20)),
        "spectrum": (power / total).tolist(),
    }


def group_shares(energy, groups, names) -> dict[str, float]:
    """Share of the total drift energy per token group (``groups`` (N,) names, ``names`` all groups)."""
    e = np.asarray(energy, dtype=np.float64)
    g = np.asarray(groups)
    total = e.sum()
    return {n: (float(e[g == n].sum() / total) if total > 0 else float("nan")) for n in names}


# --------------------------------------------------------------------------- attention stability
def _top(x: np.ndarray, k: int) -> np.ndarray:
    return np.argsort(-x, kind="stable")[:k]


def attention_stability(p, r, grid: tuple[int, int], top_fraction: float = 0.1) -> dict:
    """Stability of attention ``p`` against the reference ``r`` over an image-token grid (rows, cols)."""
    p = np.asarray(p, dtype=np.float64).ravel()
    r = np.asarray(r, dtype=np.float64).ravel()
    rows, cols = grid
    if p.shape != r.shape or len(p) != rows * cols:
        raise ValueError(f"attention maps of {len(p)} and {len(r)} tokens for a {rows}x{cols} grid")
    p, r = p / p.sum(), r / r.sum()
    k = max(1, math.ceil(top_fraction * len(p)))
    ref_top, p_top = set(_top(r, k).tolist()), set(_top(p, k).tolist())
    yy, xx = np.divmod(np.arange(len(p)), cols)
    centre = lambda m: np.array([(m * yy).sum(), (m * xx).sum()])  # noqa: E731
    mass = float(p[list(ref_top)].sum())
    corr = float(np.corrcoef(p, r)[0, 1]) if p.std() > 0 and r.std() > 0 else float("nan")
    inter = len(ref_top & p_top)
    return {
        "reference_region_mass": mass,
        "non_reference_mass": 1.0 - mass,
        "centre_shift": float(np.linalg.norm(centre(p) - centre(r))),
        "correlation": corr,
        "topk_iou": inter / len(ref_top | p_top),
        "recall": inter / len(ref_top),
    }
