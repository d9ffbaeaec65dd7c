"""The paper's headline numbers and whether a study reproduced each claim (pure functions).

Paper values are from ``../shared/paper/action-qformer.tex``: the closed-loop table
(``tab:sim2real_full_pct``; averages over its four scenarios), the abstract (fixed-instruction
correctness 22.5% -> 75.5%), the left-right cosine table (``tab:directional_distinction_main``),
the subspace table (``tab:app_subspace_stats``) and the rewrite-share table
(``tab:app_token_rewrite_share``). Ours are pooled over scenarios (and seeds).

A claim is *reproduced* when our difference has the paper's sign and the two 95% intervals do not
overlap; *same direction* when the sign matches but the intervals overlap, or there is no interval (analysis
measures of a single seed);
*opposite* when the sign is the paper's opposite and the intervals do not overlap (a measured
contradiction); *not reproduced* when there is no difference, or the sign is opposite within
overlapping intervals (or without an interval).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from aqf.reproduce.aggregate import seed_interval, separated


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


CLAIMS: tuple[Claim, ...] = (
    Claim(
        "success_generated",
        "Action QFormer raises closed-loop task success with generated instructions",
        "Task success, generated instructions (mean of 4 scenarios)",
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
        "Fixed-instruction probe correctness (all families)",
        "higher",
        0.225,
        0.755,
    ),
    Claim(
        "action_repr_cosine",
        "Under full update a left-right distinction forms in the Action QFormer's "
        "action-facing representation, not in direct fusion's",
        "Left-right cosine at Action Repr. (full update)",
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
    ),
    Claim(
        "boundary_share",
        "Action QFormer concentrates its rewriting on the instruction boundary tokens",
        "Boundary-token share of the rewriting (full update)",
        "higher",
        0.423,
        0.717,
        percent=False,
    ),
)

STATUS_REPRODUCED = "reproduced"
STATUS_DIRECTION = "same direction, not separated"
STATUS_DIRECTION_NO_CI = "same direction (no interval)"
STATUS_NOT = "not reproduced"
STATUS_OPPOSITE = "opposite"
STATUS_MISSING = "not measured"
STATUSES = (
    STATUS_REPRODUCED,
    STATUS_DIRECTION,
    STATUS_DIRECTION_NO_CI,
    STATUS_NOT,
    STATUS_OPPOSITE,
    STATUS_MISSING,
)


def judge(claim: Claim, df: dict | None, aqf: dict | None) -> str:
    """Status of ``claim`` from our two values (``{"value", "lo", "hi"[, "seed"]}``)."""
    if df is None or aqf is None or any(math.isnan(x["value"]) for x in (df, aqf)):
        return STATUS_MISSING
    diff = aqf["value"] - df["value"]
    if claim.better == "lower":
        diff = -diff
    no_interval = any(math.isnan(x.get("lo", math.nan)) for x in (df, aqf)) and not all(
        x.get("seed", {}).get("seeds", 0) >= 2 for x in (df, aqf)
    )
    if diff == 0:
        return STATUS_NOT
    if diff < 0:
        return STATUS_OPPOSITE if not no_interval and separated(df, aqf) else STATUS_NOT
    if no_interval:
        return STATUS_DIRECTION_NO_CI
    return STATUS_REPRODUCED if separated(df, aqf) else STATUS_DIRECTION


def _analysis_value(analyses: list[dict], iface: str, path: tuple[str, ...]) -> dict | None:
    vals = []
    for a in analyses:
        node = a
        for p in (f"{iface}/full_update",) + path:
            node = node.get(p) if isinstance(node, dict) else None
        if isinstance(node, (int, float)):
            vals.append(float(node))
    if not vals:
        return None
    s = seed_interval(vals)
    return s if s["seeds"] >= 2 else {"value": s["value"], "lo": float("nan"), "hi": float("nan")}


ANALYSIS_PATHS = {
    "action_repr_cosine": ("distinction", "action_repr", "cosine"),
    "effective_rank": ("rewriting", "subspace", "effective_rank"),
    "boundary_share": ("rewriting", "group_shares", "boundary"),
}


def evaluate_claims(numbers: dict, analyses: list[dict]) -> list[dict]:
    """One row per claim: paper values, ours (with intervals) and the status.

    ``numbers``: :func:`aqf.reproduce.aggregate.study_numbers` (keys ``direct_fusion`` and
    ``action_qformer``); ``analyses``: the per-seed ``analysis.json`` dicts."""
    rows = []
    for c in CLAIMS:
        if c.key in ANALYSIS_PATHS:
            table, *rest = ANALYSIS_PATHS[c.key]
            per = [
                {
                    f"{i}/full_update": a.get(table, {}).get(f"{i}/full_update", {})
                    for i in ("direct_fusion", "action_qformer")
                }
                for a in analyses
            ]
            df = _analysis_value(per, "direct_fusion", tuple(rest))
            aqf = _analysis_value(per, "action_qformer", tuple(rest))
        else:
            df = numbers.get("direct_fusion", {}).get(c.key)
            aqf = numbers.get("action_qformer", {}).get(c.key)
        rows.append(
            {
                "key": c.key,
                "statement": c.statement,
                "metric": c.metric,
                "better": c.better,
                "paper": {"direct_fusion": c.paper_df, "action_qformer": c.paper_aqf},
                "ours": {"direct_fusion": df, "action_qformer": aqf},
                "percent": c.percent,
                "status": judge(c, df, aqf),
            }
        )
    return rows


__all__ = [
    "Claim",
    "CLAIMS",
    "judge",
    "evaluate_claims",
    "STATUS_REPRODUCED",
    "STATUS_DIRECTION",
    "STATUS_DIRECTION_NO_CI",
    "STATUS_NOT",
    "STATUS_OPPOSITE",
    "STATUS_MISSING",
    "STATUSES",
]
