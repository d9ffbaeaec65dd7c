"""Numbers of a study pooled over scenarios and seeds (pure functions over results dicts).

Two intervals are kept for every pooled rate: the Wilson 95% interval of the pooled counts (it
knows the episode-level noise only) and, with two or more seeds, the Student-t 95% interval of the
per-seed rates (it also knows the training-seed noise), never narrower than the Wilson one. The
claims use the seed interval when there is one.
"""

from __future__ import annotations

import math

import numpy as np

from aqf.eval.metrics import wilson_interval
from aqf.eval.probes import FAMILIES as PROBE_FAMILIES


def seed_interval(values: list[float]) -> dict:
    """Mean and Student-t 95% interval of per-seed values (NaN interval for a single seed)."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=np.float64)
    if len(v) == 0:
        return {"value": float("nan"), "lo": float("nan"), "hi": float("nan"), "seeds": 0}
    m = float(v.mean())
    if len(v) < 2:
        return {"value": m, "lo": float("nan"), "hi": float("nan"), "seeds": 1}
    from scipy.stats import t

    h = float(t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))
    return {"value": m, "lo": m - h, "hi": m + h, "seeds": int(len(v))}


def pooled_rate(parts: list[dict]) -> dict:
    """Sums ``{"k", "n"}`` rates into one with its Wilson interval."""
    k = int(sum(p["k"] for p in parts))
    n = int(sum(p["n"] for p in parts))
    lo, hi = wilson_interval(k, n)
    return {"k": k, "n": n, "value": k / n if n else float("nan"), "lo": lo, "hi": hi}


def closed_loop_rate(result: dict, mode: str, metric: str) -> dict | None:
    """``metric`` ("success", "instruction_ood", ...) pooled over the scenarios of one result."""
    cl = result.get("closed_loop", {}).get(mode, {})
    parts = [m[metric] for m in cl.values() if metric in m]
    return pooled_rate(parts) if parts else None


def probe_rate(result: dict, family: str | None = None) -> dict | None:
    pr = result.get("probes")
    if not pr:
        return None
    return pr["overall"]["correctness"] if family is None else pr["families"].get(family, {}).get("correctness")


def across_seeds(per_seed: list[dict | None]) -> dict | None:
    """Pooled counts over seeds (Wilson) plus the across-seed interval of the per-seed rates.

    The across-seed interval is the Student-t one widened to the pooled Wilson interval where that
    is wider (seeds that happen to agree, e.g. all 0/8, would otherwise give a zero-width
    interval), and clipped to [0, 1]."""
    parts = [p for p in per_seed if p]
    if not parts:
        return None
    out = pooled_rate(parts)
    s = seed_interval([p["k"] / p["n"] for p in parts if p["n"]])
    if s["seeds"] >= 2 and not math.isnan(out["lo"]):
        s["lo"] = max(0.0, min(s["lo"], out["lo"]))
        s["hi"] = min(1.0, max(s["hi"], out["hi"]))
    out["seed"] = s
    return out


def separated(a: dict, b: dict) -> bool:
    """Whether two rates' 95% intervals (the seed interval when both have one) do not overlap."""
    ia = a.get("seed") if a.get("seed", {}).get("seeds", 0) >= 2 else a
    ib = b.get("seed") if b.get("seed", {}).get("seeds", 0) >= 2 else b
    if any(math.isnan(x) for x in (ia["lo"], ia["hi"], ib["lo"], ib["hi"])):
        return False
    return ia["hi"] < ib["lo"] or ib["hi"] < ia["lo"]


def study_numbers(results: dict[str, list[dict]]) -> dict:
    """``results``: model key ("direct_fusion", "action_qformer", ablation names) -> per-seed
    evaluation results. Returns per model the pooled closed-loop success (generated / given),
    instruction OOD and direction (generated), action direction, and probe correctness."""
    out: dict[str, dict] = {}
    for name, per_seed in results.items():
        row = {}
        for mode in ("generated", "given"):
            row[f"success_{mode}"] = across_seeds([closed_loop_rate(r, mode, "success") for r in per_seed])
            row[f"action_direction_{mode}"] = across_seeds(
                [closed_loop_rate(r, mode, "action_direction") for r in per_seed]
            )
        row["instruction_ood"] = across_seeds([closed_loop_rate(r, "generated", "instruction_ood") for r in per_seed])
        row["instruction_direction"] = across_seeds(
            [closed_loop_rate(r, "generated", "instruction_direction") for r in per_seed]
        )
        row["probe_correctness"] = across_seeds([probe_rate(r) for r in per_seed])
        for fam in PROBE_FAMILIES:
            row[f"probe_{fam}"] = across_seeds([probe_rate(r, fam) for r in per_seed])
        out[name] = row
    return out


def per_scenario_success(results: list[dict], mode: str) -> dict[str, dict]:
    """Scenario -> success pooled over seeds (with the across-seed interval)."""
    scen: dict[str, list] = {}
    for r in results:
        for sc, m in r.get("closed_loop", {}).get(mode, {}).items():
            scen.setdefault(sc, []).append(m["success"])
    return {sc: across_seeds(v) for sc, v in scen.items()}


__all__ = [
    "seed_interval",
    "pooled_rate",
    "closed_loop_rate",
    "probe_rate",
    "across_seeds",
    "separated",
    "study_numbers",
    "per_scenario_success",
]
