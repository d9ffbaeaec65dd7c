"""Numbers of a study pooled over scenarios and seeds (pure functions over results dicts).

Every pooled rate keeps the interval of its unit of independence (:mod:`aqf.stats`): task
success is Wilson over episodes; a step rate (instruction direction, OOD, action direction) is
the cluster bootstrap over episodes, resampled within scenarios (each scenario has a fixed number
of episodes by design); probe rates are the bootstrap over image-instruction items within
families. With two or more seeds a rate also carries ``seed``: the Student-t interval of its
per-seed values, the interval the claims then use. Pooled rates keep their ``clusters``
(``[k, n, stratum]``) so that a comparison of two models resamples the same units.
"""

from __future__ import annotations

import math

from aqf.eval.probes import FAMILIES as PROBE_FAMILIES
from aqf.stats import cluster_rate, seed_interval, wilson_rate

__all__ = [
    "seed_interval",
    "pooled_rate",
    "closed_loop_rate",
    "probe_rate",
    "across_seeds",
    "study_numbers",
    "per_scenario_success",
]


def pooled_rate(parts: list[dict], strata: list | None = None, seed: int = 0) -> dict:
    """Pools rates (dicts with ``k``, ``n`` and, for clustered rates, ``clusters``). Clustered
    parts pool their clusters (part ``i``'s stratum is ``strata[i]``, or the clusters' own third
    entry); parts without clusters (one outcome per unit) pool their counts into a Wilson rate over
    the unit they name (episodes by default)."""
    if not parts:
        raise ValueError("pooled_rate needs at least one part")
    if all("clusters" in p for p in parts):
        clusters = []
        for i, p in enumerate(parts):
            tag = None if strata is None else strata[i]
            for c in p["clusters"]:
                own = c[2] if len(c) > 2 else None
                clusters.append([int(c[0]), int(c[1]), _stratum(tag, own)])
        unit = parts[0].get("unit", "episodes")
        est = cluster_rate(
            [c[0] for c in clusters], [c[1] for c in clusters], unit, [c[2] for c in clusters], seed=seed
        )
        return {**est.as_dict(), "clusters": clusters}
    k = int(sum(p["k"] for p in parts))
    n = int(sum(p["n"] for p in parts))
    return wilson_rate(k, n, parts[0].get("unit", "episodes")).as_dict()


def _stratum(tag, own):
    if tag is None:
        return own
    return tag if own is None else f"{tag}/{own}"


def closed_loop_rate(result: dict, mode: str, metric: str) -> dict | None:
    """``metric`` ("success", "instruction_ood", ...) pooled over the scenarios of one result
    (clustered rates resampled within scenarios)."""
    cl = result.get("closed_loop", {}).get(mode, {})
    items = [(sc, m[metric]) for sc, m in cl.items() if metric in m]
    return pooled_rate([p for _, p in items], [sc for sc, _ in items]) if items else None


def probe_rate(result: dict, family: str | None = None, measure: str = "correctness") -> dict | None:
    """A probe rate of one result: ``measure`` ("correctness", "correct_collision_free") of the
    paper's three families pooled, or of one ``family``."""
    pr = result.get("probes")
    if not pr:
        return None
    block = pr["overall"] if family is None else pr["families"].get(family, {})
    return block.get(measure)


def across_seeds(per_seed: list[dict | None]) -> dict | None:
    """The seeds' rates pooled (their units pooled, strata kept apart per seed) plus, with two or
    more seeds, ``seed``: the Student-t interval of the per-seed rates (unit: seeds), widened to
    the pooled interval where that is wider."""
    parts = [p for p in per_seed if p]
    if not parts:
        return None
    out = pooled_rate(parts, [f"seed{i}" for i in range(len(parts))] if len(parts) > 1 else None)
    values = [p.get("value", p["k"] / p["n"] if p["n"] else math.nan) for p in parts]
    out["per_seed"] = values
    s = seed_interval(values)
    if s.units >= 2:
        seed = s.as_dict()
        if not math.isnan(out["lo"]):
            # never narrower than the pooled units' interval (seeds that happen to agree, e.g. all
            # 0/8, would give a zero-width Student-t interval), and within [0, 1]
            seed["lo"] = max(0.0, min(seed["lo"], out["lo"]))
            seed["hi"] = min(1.0, max(seed["hi"], out["hi"]))
        out["seed"] = seed
    return out


def study_numbers(results: dict[str, list[dict]]) -> dict:
    """``results``: model key ("direct_fusion", "action_qformer", ablation names) -> per-seed
    evaluation results. Returns per model the pooled closed-loop success (generated / given),
    instruction OOD and direction (generated), action direction, probe correctness and
    correct-and-collision-free probe rates, and how the episodes ended."""
    out: dict[str, dict] = {}
    for name, per_seed in results.items():
        row = {}
        for mode in ("generated", "given"):
            row[f"success_{mode}"] = across_seeds([closed_loop_rate(r, mode, "success") for r in per_seed])
            row[f"action_direction_{mode}"] = across_seeds(
                [closed_loop_rate(r, mode, "action_direction") for r in per_seed]
            )
            row[f"endings_{mode}"] = episode_endings(per_seed, mode)
        row["instruction_ood"] = across_seeds([closed_loop_rate(r, "generated", "instruction_ood") for r in per_seed])
        row["instruction_direction"] = across_seeds(
            [closed_loop_rate(r, "generated", "instruction_direction") for r in per_seed]
        )
        row["probe_correctness"] = across_seeds([probe_rate(r) for r in per_seed])
        row["probe_correct_collision_free"] = across_seeds(
            [probe_rate(r, measure="correct_collision_free") for r in per_seed]
        )
        for fam in PROBE_FAMILIES:
            row[f"probe_{fam}"] = across_seeds([probe_rate(r, fam) for r in per_seed])
            row[f"probe_{fam}_collision_free"] = across_seeds(
                [probe_rate(r, fam, "correct_collision_free") for r in per_seed]
            )
        out[name] = row
    return out


def episode_endings(per_seed: list[dict], mode: str) -> dict | None:
    """How the episodes of ``mode`` ended, summed over scenarios and seeds (None for results that
    predate the ``endings`` counts)."""
    total: dict[str, int] = {}
    for r in per_seed:
        for m in r.get("closed_loop", {}).get(mode, {}).values():
            if "endings" not in m:
                return None
            for k, v in m["endings"].items():
                total[k] = total.get(k, 0) + int(v)
    return total or None


def per_scenario_success(results: list[dict], mode: str) -> dict[str, dict]:
    """Scenario -> success pooled over seeds (with the across-seed interval)."""
    scen: dict[str, list] = {}
    for r in results:
        for sc, m in r.get("closed_loop", {}).get(mode, {}).items():
            scen.setdefault(sc, []).append(m["success"])
    return {sc: across_seeds(v) for sc, v in scen.items()}
