"""The report's headline: every claim of the paper with our values at their unit of independence,
the difference AQF - DF, the verdict and the baselines; how the episodes ended; probe correctness
beside the correct-and-collision-free rate; and ``claims.json``, the same numbers for machines."""

from __future__ import annotations

import math

from aqf.eval.metrics import ENDING_TITLES, ENDINGS
from aqf.eval.probes import FAMILY_TITLES
from aqf.eval.tables import markdown_table
from aqf.reproduce import claims as C
from aqf.stats import METHOD_TITLES, VERDICT_RULE

IFACE_SHORT = {"direct_fusion": "DF", "action_qformer": "AQF"}


def _fmt(x: dict | None, percent: bool) -> str:
    if x is None or x.get("value") is None or math.isnan(x["value"]):
        return "–"
    v, lo, hi = x["value"], x.get("lo", math.nan), x.get("hi", math.nan)
    s, f = (100, ".1f") if percent else (1, ".3f")
    base = f"{s * v:{f}}" + ("%" if percent else "")
    if lo is None or hi is None or math.isnan(lo) or math.isnan(hi):
        return base
    return f"{base} [{s * lo:{f}}, {s * hi:{f}}]"


def _unit(x: dict | None) -> str:
    if not x:
        return ""
    m = METHOD_TITLES.get(x.get("interval_method", "none"), x.get("interval_method", ""))
    return f"{m}, {x.get('units', '?')} {x.get('unit', '')}"


def _baselines_text(row: dict) -> str:
    parts = []
    for b in row.get("baselines", []):
        val = _fmt(b, row["percent"]) if "value" in b else "–"
        tag = {"trivial": "", "privileged": " (privileged)", "reference": " (comparator)"}.get(b["kind"], "")
        parts.append(f"{b['name']}{tag}: {val}" + (f" ({b['note']})" if b.get("note") else ""))
    return "; ".join(parts) or "–"


def headline_rows(rows: list[dict]) -> list[list[str]]:
    """The headline table's rows (one per claim)."""
    out = []
    for r in rows:
        df, aqf = r["ours"]["direct_fusion"], r["ours"]["action_qformer"]
        out.append(
            [
                r["metric"],
                C.format_paper_pair(r),
                _fmt(df, r["percent"]),
                _fmt(aqf, r["percent"]),
                C.signed(r["difference"], r["percent"]),
                f"**{r['status']}**",
                _baselines_text(r),
            ]
        )
    return out


HEADLINE_HEADER = ["Claim (metric)", "Paper DF / AQF", "Ours DF", "Ours AQF", "AQF - DF", "Verdict", "Baselines"]


def headline_section(doc, rows: list[dict], numbers: dict, intro: list[str]) -> None:
    """Section 1's table, the verdict rule, each row's interval and unit, how the episodes ended
    and the probe rates under both scoring rules."""
    doc.add(
        *intro,
        markdown_table(HEADLINE_HEADER, headline_rows(rows)),
        "",
        f"**Verdict rule.** {VERDICT_RULE}",
        "",
        "**Intervals and units** (95%):",
        "",
    )
    for r in rows:
        d = r["difference"]
        note = f" {r['note'][0].upper()}{r['note'][1:]}." if r.get("note") else ""
        doc.add(
            f"- {r['metric']}: ours by {_unit(r['ours']['direct_fusion']) or 'no interval'}; the difference by "
            f"{_unit(d) or 'no interval'}.{note}"
        )
    doc.add("")
    by = C.status_counts(rows)
    names = lambda s: "; ".join(by[s]) or "none"  # noqa: E731
    doc.add(
        f"**Plain statement.** Reproduced (the paper's sign, separated): {names(C.STATUS_REPRODUCED)}. "
        f"Opposite (the other sign, separated): {names(C.STATUS_OPPOSITE)}. Not separated (the "
        f"difference's interval holds zero, whatever its sign): {names(C.STATUS_NOT_SEPARATED)}."
        + (f" Not measured: {names(C.STATUS_MISSING)}." if by[C.STATUS_MISSING] else ""),
        "",
    )
    endings_table(doc, numbers)
    probe_rules_table(doc, numbers)


def endings_table(doc, numbers: dict) -> None:
    """How each headline model's closed-loop episodes ended, as counts."""
    rows = []
    for iface in C.IFACES:
        for mode in ("generated", "given"):
            e = (numbers.get(iface) or {}).get(f"endings_{mode}")
            if not e:
                continue
            total = sum(e[k] for k in ENDINGS)
            rows.append(
                [IFACE_SHORT[iface], mode, str(total)] + [str(e[k]) for k in ENDINGS] + [str(e["with_collision"])]
            )
    if not rows:
        return
    doc.add(
        "**What success measures: how the episodes ended** (counts over the four scenarios). An episode "
        "ends on a stop (the generated or given instruction says `stop`, or the chosen trajectory stands "
        "still), at the step or time cap, or on a crash; collisions do not end it. With generated "
        "instructions, a stop short of the goal is the shared language model's decision, so a low "
        "success rate there measures premature stops as much as the policy.",
        "",
        markdown_table(
            ["Model", "Instructions", "Episodes"] + [ENDING_TITLES[k] for k in ENDINGS] + ["with a collision"], rows
        ),
        "",
    )


def probe_rules_table(doc, numbers: dict) -> None:
    """Probe correctness beside correct-and-collision-free, per family, for both headline models."""
    rows = []
    fams = [("correctness", "probe_correctness", "probe_correct_collision_free", "three families pooled")] + [
        (f, f"probe_{f}", f"probe_{f}_collision_free", FAMILY_TITLES.get(f, f)) for f in FAMILY_TITLES
    ]
    for _, plain, strict, title in fams:
        cells = []
        for iface in C.IFACES:
            n = numbers.get(iface) or {}
            p, s = n.get(plain), n.get(strict)
            if p is None:
                cells = []
                break
            cells += [_fmt(C._estimate_of(p), True), _fmt(C._estimate_of(s), True)]
        if cells:
            rows.append([title] + cells)
    if not rows:
        return
    doc.add(
        "**Probe scoring.** The paper scores a probe sample's correctness and, separately, its collisions "
        "with forbidden regions; the headline claim uses the strict rule, correct **and** collision-free. "
        "Intervals: bootstrap over image-instruction items (8 samples each).",
        "",
        markdown_table(
            ["Family", "DF correct", "DF correct and collision-free", "AQF correct", "AQF correct and collision-free"],
            rows,
        ),
        "",
    )


def claims_json(rows: list[dict], numbers: dict, seeds: list[int], preset: str) -> dict:
    """``claims.json``: every claim with its difference AQF - DF as ``value`` / ``lo`` / ``hi`` /
    ``interval_method`` / ``unit``, each interface's own estimate under ``ours``, the verdict as
    ``status``, the baselines; the rule; and how the episodes ended."""
    claims = []
    for r in rows:
        d = r["difference"] or {}
        claims.append(
            {
                "key": r["key"],
                "statement": r["statement"],
                "metric": r["metric"],
                "better": r["better"],
                "quantity": "AQF - DF",
                "value": d.get("value"),
                "lo": d.get("lo"),
                "hi": d.get("hi"),
                "interval_method": d.get("interval_method", "none"),
                "unit": d.get("unit"),
                "status": r["status"],
                "paper": r["paper"],
                "ours": r["ours"],
                "baselines": r["baselines"],
                "note": r.get("note", ""),
                **({"per_seed": r["per_seed"]} if r.get("per_seed") else {}),
            }
        )
    endings = {
        iface: {mode: (numbers.get(iface) or {}).get(f"endings_{mode}") for mode in ("generated", "given")}
        for iface in C.IFACES
    }
    return _finite_or_null(
        {
            "preset": preset,
            "seeds": len(seeds),
            "seed_list": list(seeds),
            "rule": VERDICT_RULE,
            "interval_level": 0.95,
            "claims": claims,
            "endings": endings,
        }
    )


def _finite_or_null(x):
    """NaN and infinities as JSON null (a missing interval), so that any JSON reader takes the file."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_or_null(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite_or_null(v) for v in x]
    return x


__all__ = ["headline_section", "headline_rows", "claims_json", "HEADLINE_HEADER"]
