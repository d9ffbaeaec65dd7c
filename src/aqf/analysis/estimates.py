"""Intervals for the analysis measures the paper's claims read, by a bootstrap over held-out rows.

The left-right cosine at Action Repr., and the effective rank and boundary-token share of the
instruction-token rewriting, are statistics of a set of held-out rows (the analysis split's
explicit left / right rows). Their unit of independence is the row: one bootstrap replicate
resamples the rows with replacement within each class (left, right), and every statistic of every
interface is computed on the same replicate, so the difference between two interfaces (all rows
go through both) gets a paired interval.

Each measure also gets the baseline that says what its value means:

* cosine: the same cosine at Img. Repr., the image side that does not see the instruction
  (a representation blind to left and right gives 1);
* effective rank: the effective rank of an isotropic Gaussian rewriting of the same shape (tokens
  x hidden size; a rewriting with no preferred direction), and the numerical rank of the measured
  rewriting (how many directions the site can rewrite at all: at the embedding layer, about the
  number of distinct token ids);
* boundary share: the boundary tokens' share of the instruction tokens (what a rewriting spread
  evenly over the tokens would give).

A resample repeats rows, and repeated tokens concentrate the rewriting's spectrum, so the
bootstrap replicates of the effective rank sit below the full-data value (the percentile interval
is shifted down, the more so the fewer the rows); the paired difference of two interfaces carries
the same shift on both sides.
"""

from __future__ import annotations

import numpy as np

from aqf.analysis import measures as M
from aqf.analysis.extract import Features
from aqf.stats import from_replicates

MEASURES = ("action_repr_cosine", "effective_rank", "boundary_share")


def _stats(f: Features, ref: Features | None, idx: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """The three measures of one full-update run on rows ``idx`` (with repeats)."""
    lab = labels[idx]
    x = f.action_repr[idx]
    out = {"action_repr_cosine": M.mean_cosine(x[lab == "left"], x[lab == "right"])}
    if ref is not None:
        h = np.concatenate([f.tokens[i] for i in idx])
        r = np.concatenate([ref.tokens[i] for i in idx])
        groups = np.asarray(sum((ref.groups[i] for i in idx), []))
        out["effective_rank"] = M.subspace_stats(h - r)["effective_rank"]
        e = M.drift_energy(h, r)
        out["boundary_share"] = float(e[groups == "boundary"].sum() / e.sum()) if e.sum() > 0 else float("nan")
    return out


def _baselines(f: Features, ref: Features | None, labels: np.ndarray, seed: int) -> dict[str, dict]:
    n = len(labels)
    img = f.img_repr[:n]
    out = {
        "action_repr_cosine": {
            "img_repr_cosine": M.mean_cosine(img[labels == "left"], img[labels == "right"]),
        }
    }
    if ref is not None:
        h = np.concatenate(f.tokens[:n])
        r = np.concatenate(ref.tokens[:n])
        spectrum = np.linalg.svd(h - r, compute_uv=False) ** 2
        rng = np.random.default_rng(seed)
        out["effective_rank"] = {
            "isotropic": M.subspace_stats(rng.normal(size=h.shape))["effective_rank"],
            "numerical_rank": int((spectrum > spectrum.max() * 1e-10).sum()) if spectrum.size else 0,
            "tokens": int(h.shape[0]),
            "hidden_size": int(h.shape[1]),
        }
        groups = sum(ref.groups[:n], [])
        out["boundary_share"] = {"uniform": groups.count("boundary") / len(groups) if groups else float("nan")}
    return out


def claim_estimates(
    feats: dict[tuple[str, str], Features],
    labels: list[str],
    full: str,
    reference: str,
    n_boot: int = 1000,
    seed: int = 0,
) -> dict:
    """``{"runs": {iface: {measure: Estimate dict, ...}}, "differences": {"b-a": {measure: ...}},
    "baselines": {iface: {...}}, "n_boot", "rows"}`` for every interface with a ``full`` run in
    ``feats`` (keyed ``(interface, routing)``); the rewriting measures need the interface's
    ``reference`` run. The first ``len(labels)`` rows of every feature set are the left / right rows."""
    lab = np.asarray(labels)
    ifaces = [i for (i, r) in feats if r == full]
    runs = {i: (feats[(i, full)], feats.get((i, reference))) for i in ifaces}
    n = len(lab)
    rng = np.random.default_rng(seed)
    classes = [np.flatnonzero(lab == c) for c in dict.fromkeys(lab)]
    point = {i: _stats(f, r, np.arange(n), lab) for i, (f, r) in runs.items()}
    reps: dict[str, dict[str, list[float]]] = {i: {m: [] for m in point[i]} for i in runs}
    for _ in range(n_boot):
        idx = np.concatenate([c[rng.integers(0, len(c), len(c))] for c in classes])
        for i, (f, r) in runs.items():
            for m, v in _stats(f, r, idx, lab).items():
                reps[i][m].append(v)
    out: dict = {"rows": n, "n_boot": n_boot, "runs": {}, "differences": {}, "baselines": {}}
    for i in runs:
        out["runs"][i] = {
            m: from_replicates(point[i][m], np.asarray(reps[i][m]), "rows", n).as_dict() for m in point[i]
        }
        out["baselines"][i] = _baselines(*runs[i], lab, seed)
    for a_ix, a in enumerate(ifaces):
        for b in ifaces[a_ix + 1 :]:
            common = [m for m in point[a] if m in point[b]]
            out["differences"][f"{b}-{a}"] = {
                m: from_replicates(
                    point[b][m] - point[a][m], np.asarray(reps[b][m]) - np.asarray(reps[a][m]), "rows", n
                ).as_dict()
                for m in common
            }
    return out


__all__ = ["MEASURES", "claim_estimates"]
