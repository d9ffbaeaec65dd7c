"""The paper's headline claims, our two values with intervals at their unit of independence, the
difference AQF - DF with its interval, the verdict and the baselines (pure functions).

Paper values are from ``../shared/paper/action-qformer.tex``: the closed-loop table
(``tab:sim2real_full_pct``; averages over its four scenarios), the abstract (fixed-instruction
correctness 22.5% -> 75.5%), the left-right cosine table (``tab:directional_distinction_main``),
the subspace table (``tab:app_subspace_stats``) and the rewrite-share table
(``tab:app_token_rewrite_share``). Ours are pooled over scenarios (and seeds).

The verdict is :data:`aqf.stats.VERDICT_RULE`: only the interval of the difference decides, and a
difference whose interval holds zero is ``not separated`` whatever its sign.

Units: task success is one outcome per episode (Wilson; the difference by Newcombe's interval);
instruction OOD and direction are rates over the control steps of episodes (cluster bootstrap
over episodes, within scenarios); the probe claim is the correct-and-collision-free rate of the
8 samples of each image-instruction item (bootstrap over items, within families); the analysis
measures are statistics of held-out rows (row bootstrap, paired across the interfaces). With two
seeds or more, the seed-level interval (Student-t; the difference by Welch's t) decides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from aqf.stats import (
    NOT_MEASURED,
    OPPOSITE,
    REPRODUCED,
    VERDICT_RULE,
    VERDICTS,
    Estimate,
    cluster_difference,
    from_dict,
    newcombe_difference,
    seed_interval,
    verdict,
    welch_difference,
)

STATUS_REPRODUCED = REPRODUCED
STATUS_OPPOSITE = OPPOSITE
STATUS_NOT_SEPARATED = "not separated"
STATUS_MISSING = NOT_MEASURED
STATUSES = VERDICTS


def _avg(*xs: float) -> float:
    return sum(xs) / len(xs)


@dataclass(frozen=True)
class Claim:
    key: str
    statement: str
    metric: str
    better: str  # "higher" or "lower": which way the Action QFormer should differ
    paper_df: float
    paper_aqf: float
    percent: bool = True
    note: str = ""  # what to keep in mind when comparing ours with the paper's


CLAIMS: tuple[Claim, ...] = (
    Claim(
        "success_generated",
        "Action QFormer raises closed-loop task success with generated instructions",
        "Task success, generated instructions",
        "higher",
        0.188,
        0.563,
    ),
    Claim(
        "instruction_ood",
        "Action QFormer nearly eliminates instruction OOD generations",
        "Instruction OOD rate, generated instructions",
        "lower",
        _avg(1.0, 0.972, 1.0, 1.0),
        0.0,
    ),
    Claim(
        "instruction_direction",
        "Action QFormer's generated instructions point the right way more often",
        "Instruction direction correctness",
        "higher",
        _avg(0.803, 0.75, 0.464, 0.229),
        _avg(0.959, 0.976, 0.588, 1.0),
    ),
    Claim(
        "success_given",
        "With given instructions the gap shrinks but Action QFormer keeps an advantage",
        "Task success, given instructions",
        "higher",
        _avg(0.75, 0.875, 0.25, 0.25),
        _avg(1.0, 0.875, 0.875, 0.875),
    ),
    Claim(
        "probe_correctness",
        "Action QFormer raises fixed-instruction action-generation correctness",
        "Fixed-instruction probes, correct and collision-free (three families)",
        "higher",
        0.225,
        0.755,
        note="the paper's 22.5% / 75.5% is its correctness; its probes also score collisions with forbidden regions",
    ),
    Claim(
        "action_repr_cosine",
        "Under full update a left-right distinction forms in the Action QFormer's "
        "action-facing representation, not in direct fusion's",
        "Left-right cosine at Action Repr. (full update, analysis split)",
        "lower",
        0.931,
        0.520,
        percent=False,
    ),
    Claim(
        "effective_rank",
        "Action QFormer spreads upstream rewriting over a less concentrated subspace",
        "Effective rank of the rewriting (full update vs reference)",
        "higher",
        29.41,
        65.68,
        percent=False,
        note="not comparable with the paper's: ours rewrites the states at the site the interfaces read "
        "(the rank is bounded by its numerical rank, given beside it); the paper's, the 3B model's last layer",
    ),
    Claim(
        "boundary_share",
        "Action QFormer concentrates its rewriting on the instruction boundary tokens",
        "Boundary-token share of the rewriting (full update)",
        "higher",
        0.423,
        0.717,
        percent=False,
        note="not comparable with the paper's for the same reason as the effective rank; a rewriting spread "
        "evenly over the tokens gives the boundary tokens' share (beside it)",
    ),
)

CLAIM_KEYS = tuple(c.key for c in CLAIMS)
# the study_numbers key each closed-loop / probe claim reads (the analysis claims read analysis.json)
NUMBER_KEYS = {
    "success_generated": "success_generated",
    "instruction_ood": "instruction_ood",
    "instruction_direction": "instruction_direction",
    "success_given": "success_given",
    "probe_correctness": "probe_correct_collision_free",
}
ANALYSIS_CLAIMS = ("action_repr_cosine", "effective_rank", "boundary_share")
IFACES = ("direct_fusion", "action_qformer")


def _estimate_of(x: dict | None) -> dict | None:
    """The value a claim shows for one model: the seed-level estimate with two seeds or more,
    else the pooled one (without its clusters)."""
    if x is None:
        return None
    if x.get("seed"):
        return dict(x["seed"])
    return {k: v for k, v in x.items() if k not in ("clusters", "per_seed")}


def difference(df: dict | None, aqf: dict | None) -> dict | None:
    """AQF - DF of two pooled study numbers, at their unit (see the module docstring)."""
    if df is None or aqf is None or any(math.isnan(x.get("value", math.nan)) for x in (df, aqf)):
        return None
    if df.get("seed") and aqf.get("seed"):
        w = welch_difference(df["per_seed"], aqf["per_seed"]).as_dict()
        pooled = difference({k: v for k, v in df.items() if k != "seed"}, {k: v for k, v in aqf.items() if k != "seed"})
        if pooled and not math.isnan(pooled.get("lo", math.nan)) and not math.isnan(w.get("lo", math.nan)):
            # never narrower than the pooled units' difference (seeds that agree by chance)
            w["lo"], w["hi"] = min(w["lo"], pooled["lo"]), max(w["hi"], pooled["hi"])
        return w
    if "clusters" in df and "clusters" in aqf:
        return cluster_difference(df["clusters"], aqf["clusters"], df.get("unit", "episodes")).as_dict()
    if df.get("interval_method", "wilson") == "wilson" and "k" in df and "k" in aqf:
        return newcombe_difference(df["k"], df["n"], aqf["k"], aqf["n"], df.get("unit", "episodes")).as_dict()
    return Estimate(aqf["value"] - df["value"], math.nan, math.nan, "none", df.get("unit", "episodes"), 0).as_dict()


def _analysis_pair(analyses: list[dict], key: str) -> tuple[dict | None, dict | None, dict | None, dict]:
    """(DF, AQF, AQF - DF, baselines) of an analysis claim: the row-bootstrap estimates of one seed,
    or with two seeds or more the seed-level ones."""
    per = {i: [] for i in IFACES}
    diffs, baselines = [], {}
    for a in analyses:
        est = a.get("estimates") or {}
        for i in IFACES:
            v = (est.get("runs", {}).get(i) or {}).get(key)
            if v is None:  # an analysis from before the estimates: the bare value
                node = a.get(_LEGACY[key][0], {}).get(f"{i}/full_update", {})
                for p in _LEGACY[key][1:]:
                    node = node.get(p, {}) if isinstance(node, dict) else {}
                v = {"value": node, "lo": math.nan, "hi": math.nan} if isinstance(node, (int, float)) else None
            per[i].append(v)
            if v is not None and i not in baselines:
                baselines[i] = (est.get("baselines", {}).get(i) or {}).get(key, {})
        d = est.get("differences", {})
        if "action_qformer-direct_fusion" in d:
            diffs.append(d["action_qformer-direct_fusion"].get(key))
        elif "direct_fusion-action_qformer" in d:
            r = d["direct_fusion-action_qformer"].get(key)
            diffs.append(None if r is None else {**r, "value": -r["value"], "lo": -r["hi"], "hi": -r["lo"]})
    if not analyses or any(v is None for i in IFACES for v in per[i]):
        return None, None, None, baselines
    if len(analyses) >= 2:
        df, aqf = ([x["value"] for x in per[i]] for i in IFACES)
        return (
            seed_interval(df).as_dict(),
            seed_interval(aqf).as_dict(),
            welch_difference(df, aqf).as_dict(),
            baselines,
        )
    d = diffs[0] if diffs and diffs[0] is not None else None
    if d is None:
        d = Estimate(
            per["action_qformer"][0]["value"] - per["direct_fusion"][0]["value"], math.nan, math.nan, "none", "rows", 0
        ).as_dict()
    return per["direct_fusion"][0], per["action_qformer"][0], d, baselines


_LEGACY = {
    "action_repr_cosine": ("distinction", "action_repr", "cosine"),
    "effective_rank": ("rewriting", "subspace", "effective_rank"),
    "boundary_share": ("rewriting", "group_shares", "boundary"),
}


def evaluate_claims(numbers: dict, analyses: list[dict], baselines: dict | None = None) -> list[dict]:
    """One row per claim: the paper's values, ours (``value``, ``lo``, ``hi``, ``interval_method``,
    ``unit``), the difference AQF - DF with its interval, the verdict and the baselines.

    ``numbers``: :func:`aqf.reproduce.aggregate.study_numbers` (keys ``direct_fusion`` and
    ``action_qformer``); ``analyses``: the per-seed ``analysis.json`` dicts; ``baselines``:
    claim key -> baseline rows (:func:`aqf.reproduce.claim_baselines.claim_baselines`)."""
    rows = []
    for c in CLAIMS:
        extra: dict = {}
        if c.key in ANALYSIS_CLAIMS:
            df, aqf, diff, base = _analysis_pair(analyses, c.key)
            extra["analysis_baselines"] = base
        else:
            nk = NUMBER_KEYS[c.key]
            rdf = numbers.get("direct_fusion", {}).get(nk)
            raqf = numbers.get("action_qformer", {}).get(nk)
            df, aqf, diff = _estimate_of(rdf), _estimate_of(raqf), difference(rdf, raqf)
            if rdf and rdf.get("per_seed") and len(rdf["per_seed"]) > 1:
                extra["per_seed"] = {"direct_fusion": rdf["per_seed"], "action_qformer": raqf["per_seed"]}
        rows.append(
            {
                "key": c.key,
                "statement": c.statement,
                "metric": c.metric,
                "better": c.better,
                "paper": {"direct_fusion": c.paper_df, "action_qformer": c.paper_aqf},
                "ours": {"direct_fusion": df, "action_qformer": aqf},
                "difference": diff,
                "percent": c.percent,
                "status": verdict(diff, c.better) if df is not None and aqf is not None else NOT_MEASURED,
                "baselines": (baselines or {}).get(c.key, []),
                "note": c.note,
                **extra,
            }
        )
    return rows


def status_counts(rows: list[dict]) -> dict[str, list[str]]:
    """Verdict -> the metrics that have it."""
    return {s: [r["metric"] for r in rows if r["status"] == s] for s in STATUSES}


def format_paper_pair(row: dict) -> str:
    """The paper's two values of a claim row ("18.8% / 56.3%")."""
    f = (lambda v: f"{100 * v:.1f}%") if row["percent"] else (lambda v: f"{v:.3f}")  # noqa: E731
    return f"{f(row['paper']['direct_fusion'])} / {f(row['paper']['action_qformer'])}"


def signed(diff: dict | None, percent: bool) -> str:
    """The difference AQF - DF as a signed number with its interval ("+2.3 points [-3.1, +7.8]")."""
    if diff is None:
        return "–"
    e = from_dict(diff)
    scale, unit, fmt = (100, " points", "+.1f") if percent else (1, "", "+.3f")
    base = f"{scale * e.value:{fmt}}{unit}"
    return base if not e.has_interval else f"{base} [{scale * e.lo:{fmt}}, {scale * e.hi:{fmt}}]"


__all__ = [
    "Claim",
    "CLAIMS",
    "CLAIM_KEYS",
    "VERDICT_RULE",
    "difference",
    "evaluate_claims",
    "status_counts",
    "signed",
    "format_paper_pair",
    "STATUS_REPRODUCED",
    "STATUS_OPPOSITE",
    "STATUS_NOT_SEPARATED",
    "STATUS_MISSING",
    "STATUSES",
]
