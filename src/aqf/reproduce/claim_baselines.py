"""The baselines beside each of the paper's claims: what an agent that ignores the instruction (or
the frame) gets, and what a privileged one gets, measured on the same episodes, items and rows.

* closed loop (the study's ``baselines`` stage, the same episodes as every policy): ``always turn
  left`` (trivial: a constant in-grammar instruction, blind to the frame), the ``visible-goal
  rule`` (privileged: it is told where the goal is whenever the goal is in view) and the ``oracle``
  (privileged: the expert's path and instructions);
* probes (:mod:`aqf.eval.probe_baselines`, the same items): the best instruction-blind chunk of
  each family pooled (trivial), and on object grounding a line at a random object of the room
  and a line at the target's endpoint region (both privileged: they know where the objects are);
* analysis (:mod:`aqf.analysis.estimates`): the image side's cosine, an isotropic rewriting's
  effective rank and the site's numerical rank, the boundary tokens' share of the tokens; and
  each interface's own ``action_update_blocked`` reference where the measure has one.
"""

from __future__ import annotations

import math

from aqf.eval.probes import PAPER_FAMILIES
from aqf.reproduce.aggregate import closed_loop_rate
from aqf.stats import wilson_rate

TRIVIAL, PRIVILEGED, REFERENCE = "trivial", "privileged", "reference"
CLOSED_LOOP_AGENTS = (
    ("always turn left", TRIVIAL),
    ("visible-goal rule", PRIVILEGED),
    ("oracle", PRIVILEGED),
)
CLOSED_LOOP_METRICS = {  # claim -> (mode, metric)
    "success_generated": ("generated", "success"),
    "success_given": ("given", "success"),
    "instruction_ood": ("generated", "instruction_ood"),
    "instruction_direction": ("generated", "instruction_direction"),
}


def _row(name: str, kind: str, est: dict | None, note: str = "") -> dict:
    est = {k: v for k, v in (est or {}).items() if k != "clusters"}
    return {"name": name, "kind": kind, **est, **({"note": note} if note else {})}


def _closed_loop(baselines: dict) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for claim, (mode, metric) in CLOSED_LOOP_METRICS.items():
        rows = []
        for agent, kind in CLOSED_LOOP_AGENTS:
            res = {"closed_loop": baselines.get(agent, {})}
            r = closed_loop_rate(res, mode, metric)
            if r is None or not r.get("n"):
                continue
            note = ""
            if metric != "success":
                per = [m[metric]["value"] for m in res["closed_loop"].get(mode, {}).values() if m[metric].get("n")]
                if per:
                    note = f"{100 * min(per):.1f}-{100 * max(per):.1f}% by scenario"
            rows.append(_row(agent, kind, r, note))
        out[claim] = rows
    return out


def _pooled_probe(per_family: dict, pick: str, rates: str, families) -> dict | None:
    k = n = 0
    for fam in families:
        b = per_family.get(fam)
        if not b or rates not in b:
            continue
        r = b[rates][b[pick]]
        k, n = k + r["k"], n + r["n"]
    return wilson_rate(k, n, "items").as_dict() if n else None


def _probes(probe_baselines: dict | None) -> list[dict]:
    if not probe_baselines:
        return []
    rows = []
    blind = _pooled_probe(probe_baselines, "best_blind_collision_free", "rates_collision_free", PAPER_FAMILIES)
    if blind is not None:
        names = ", ".join(
            f"{f}: {probe_baselines[f]['best_blind_collision_free']}" for f in PAPER_FAMILIES if f in probe_baselines
        )
        rows.append(_row("best instruction-blind chunk per family", TRIVIAL, blind, names))
    og = probe_baselines.get("object_grounding", {})
    for name, title in (("random_object", "a line at a random object"), ("aim_at_target", "a line at the target")):
        r = (og.get("rates_collision_free") or {}).get(name)
        if r:
            rows.append(_row(title, PRIVILEGED, {**r, "unit": "items"}, "object grounding items only"))
    return rows


def _analysis(analyses: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {"action_repr_cosine": [], "effective_rank": [], "boundary_share": []}
    if not analyses:
        return out
    a = analyses[0]  # the first seed's (the baselines are properties of the data and the site)
    base = (a.get("estimates") or {}).get("baselines", {})
    for iface, b in base.items():
        cos = b.get("action_repr_cosine", {}).get("img_repr_cosine")
        if cos is not None:
            out["action_repr_cosine"].append(
                _row(
                    f"Img. Repr. cosine ({iface})", TRIVIAL, {"value": cos}, "the image side, blind to the instruction"
                )
            )
        er = b.get("effective_rank")
        if er:
            out["effective_rank"].append(
                _row(
                    f"isotropic rewriting ({iface})",
                    TRIVIAL,
                    {"value": er["isotropic"]},
                    f"{er['tokens']} tokens x {er['hidden_size']} dims",
                )
            )
            out["effective_rank"].append(
                _row(
                    f"numerical rank of the rewriting ({iface})",
                    REFERENCE,
                    {"value": float(er["numerical_rank"])},
                    "the most directions this site's rewriting spans",
                )
            )
        bs = b.get("boundary_share", {}).get("uniform")
        if bs is not None and not math.isnan(bs):
            out["boundary_share"].append(
                _row(f"uniform rewriting ({iface})", TRIVIAL, {"value": bs}, "the boundary tokens' share of the tokens")
            )
    for iface in ("direct_fusion", "action_qformer"):
        ref = a.get("distinction", {}).get(f"{iface}/action_update_blocked", {}).get("action_repr", {}).get("cosine")
        if ref is not None:
            out["action_repr_cosine"].append(
                _row(f"{iface} action_update_blocked", REFERENCE, {"value": ref}, "its reference")
            )
    return out


def claim_baselines(closed_loop_baselines: dict, probe_baselines: dict | None, analyses: list[dict]) -> dict:
    """Claim key -> baseline rows (``name``, ``kind``: trivial | privileged | reference, the value
    with its interval where it has one, a ``note``). ``closed_loop_baselines``: a baseline
    evaluation's ``results["baselines"]``; ``probe_baselines``: a probe ``metrics.json``'s
    ``baselines``; ``analyses``: the per-seed ``analysis.json`` dicts."""
    out = _closed_loop(closed_loop_baselines or {})
    out["probe_correctness"] = _probes(probe_baselines)
    out.update(_analysis(analyses))
    return out


__all__ = ["claim_baselines", "TRIVIAL", "PRIVILEGED", "REFERENCE"]
