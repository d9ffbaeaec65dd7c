"""Result tables in the paper's layout (Markdown and CSV) from one or more runs' ``results.json``.

* closed loop, percentages (Table "Full perception-to-instruction-to-action results"): one row per
  model and scenario; without provided instructions: instruction direction, instruction OOD rate,
  action direction, average collisions, task success; with given instructions: average
  collisions, task success. Every cell carries its 95% interval in brackets;
* closed loop, raw counts (its Supplement twin): k/n, collision totals;
* closed loop, extended: SPL and final distance to goal in both modes, failed episodes, steps;
* probes: one row per model and family: correctness (all samples and representatives), collision
  rate, quality.
"""

from __future__ import annotations

import csv
import io
import math

SCENARIO_TITLES = {
    "fridge_far_target": "Fridge (far target)",
    "door_obstacle": "Door (obstacle)",
    "chair_turn_around": "Chair (turn-around)",
    "table_sharp_turn": "Table (sharp turn)",
    "fridge_far_target_long": "Fridge (long ObjectNav)",
    "chair_turn_around_long": "Chair (long ObjectNav)",
    "table_sharp_turn_long": "Table (long ObjectNav)",
    "objectnav": "ObjectNav (any)",
}
PROBE_TITLES = {
    "directional_control": "Directional control",
    "object_grounding": "Object grounding",
    "motion_templates": "Motion templates",
    "object_located": "Object located by its side (diagnostic)",
    "overall": "Overall (the paper's three families)",
}


def _nan(x) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def pct(r: dict | None, ci: bool = True) -> str:
    if r is None or _nan(r.get("value")):
        return "–"
    s = f"{100 * r['value']:.1f}%"
    return s + f" [{100 * r['lo']:.1f}, {100 * r['hi']:.1f}]" if ci else s


def num(m: dict | None, ci: bool = True, nd: int = 2) -> str:
    if m is None or _nan(m.get("value")):
        return "–"
    s = f"{m['value']:.{nd}f}"
    return s + f" [{m['lo']:.{nd}f}, {m['hi']:.{nd}f}]" if ci and not _nan(m.get("lo")) else s


def frac(r: dict | None) -> str:
    return "–" if r is None or not r.get("n") else f"{r['k']}/{r['n']}"


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _scenarios(results: list[dict]) -> list[str]:
    seen: dict[str, None] = {}
    for res in results:
        for mode in res.get("closed_loop", {}).values():
            for sc in mode:
                seen[sc] = None
    order = list(SCENARIO_TITLES)
    return sorted(seen, key=lambda sc: order.index(sc) if sc in order else len(order))


def with_baselines(results: list[dict]) -> list[dict]:
    """``results`` followed by the reference agents of the first run that has them (runs evaluated on
    the same episodes share them), each as a pseudo-run named "Baseline: ..."."""
    base = next((r["baselines"] for r in results if r.get("baselines")), {})
    order = ("oracle", "always turn left", "visible-goal rule")
    names = sorted(base, key=lambda n: (order.index(n) if n in order else len(order), n))
    return [r for r in results if r.get("closed_loop") or r.get("probes")] + [
        {"model": f"Baseline: {name}", "closed_loop": base[name], "baseline": True} for name in names
    ]


def closed_loop_tables(results: list[dict]) -> dict[str, str]:
    """Markdown tables ``percent``, ``raw`` and ``extended`` (empty dict without closed-loop results);
    the baselines (oracle, always "turn left", visible-goal rule) follow the models."""
    scen = _scenarios(with_baselines(results))
    if not scen:
        return {}
    pct_rows, raw_rows, ext_rows = [], [], []
    for res in with_baselines(results):
        cl = res.get("closed_loop", {})
        gen, giv = cl.get("generated", {}), cl.get("given", {})
        for sc in scen:
            g, v = gen.get(sc), giv.get(sc)
            title = SCENARIO_TITLES.get(sc, sc)
            gg = g or {}
            vv = v or {}
            pct_rows.append(
                [
                    res["model"],
                    title,
                    pct(gg.get("instruction_direction")),
                    pct(gg.get("instruction_ood")),
                    pct(gg.get("action_direction")),
                    num(gg.get("collisions")),
                    pct(gg.get("success")),
                    num(vv.get("collisions")),
                    pct(vv.get("success")),
                ]
            )

            def coll(m):
                return "–" if not m else f"{int(m['collisions']['total'])}"

            raw_rows.append(
                [
                    res["model"],
                    title,
                    frac(gg.get("instruction_direction")),
                    frac(gg.get("instruction_ood")),
                    frac(gg.get("action_direction")),
                    coll(g),
                    frac(gg.get("success")),
                    coll(v),
                    frac(vv.get("success")),
                ]
            )
            ext_rows.append(
                [
                    res["model"],
                    title,
                    num(gg.get("spl")),
                    num(gg.get("distance_to_goal")),
                    str(gg.get("failed", "–")),
                    str(gg.get("control_steps", "–")),
                    _stops(gg),
                    pct(vv.get("action_direction")),
                    num(vv.get("spl")),
                    num(vv.get("distance_to_goal")),
                    str(vv.get("failed", "–")),
                    str(vv.get("control_steps", "–")),
                    _stops(vv),
                ]
            )
    h_pct = [
        "Model",
        "Scenario",
        "Instruction Direction ↑",
        "Instruction OOD Rate ↓",
        "Action Direction ↑",
        "Average Collisions ↓",
        "Task Success ↑",
        "Given: Average Collisions ↓",
        "Given: Task Success ↑",
    ]
    h_raw = [
        "Model",
        "Scenario",
        "Instruction Direction ↑",
        "Instruction OOD Rate ↓",
        "Action Direction ↑",
        "Number of Collisions ↓",
        "Task Success ↑",
        "Given: Number of Collisions ↓",
        "Given: Task Success ↑",
    ]
    h_ext = [
        "Model",
        "Scenario",
        "SPL ↑",
        "Distance to goal (m) ↓",
        "Failed episodes",
        "Control steps",
        "Stops (instruction / still)",
        "Given: Action Direction ↑",
        "Given: SPL ↑",
        "Given: Distance to goal (m) ↓",
        "Given: Failed episodes",
        "Given: Control steps",
        "Given: Stops (instruction / still)",
    ]
    return {
        "percent": markdown_table(h_pct, pct_rows),
        "raw": markdown_table(h_raw, raw_rows),
        "extended": markdown_table(h_ext, ext_rows),
    }


def _stops(m: dict) -> str:
    """Which rule stopped the episodes: "k_instruction / k_still"."""
    by = m.get("stopped_by") if m else None
    return "–" if not by else f"{by.get('instruction', 0)} / {by.get('still', 0)}"


def probe_table(results: list[dict]) -> str:
    rows = []
    for res in results:
        pr = res.get("probes")
        if not pr:
            continue
        for fam, m in list(pr["families"].items()) + [("overall", pr["overall"])]:
            rows.append(
                [
                    res["model"],
                    PROBE_TITLES.get(fam, fam),
                    pct(m["correctness"]),
                    f"{frac(m['correctness'])}",
                    pct(m.get("correct_collision_free")),
                    pct(m["representative_correctness"]),
                    pct(m["collision"]),
                    num(m["quality"]),
                ]
            )
    if not rows:
        return ""
    return markdown_table(
        [
            "Model",
            "Family",
            "Correctness ↑",
            "Correct samples",
            "Correct and collision-free ↑",
            "Representative correctness ↑",
            "Collision ↓",
            "Quality ↑",
        ],
        rows,
    )


PROBE_BASELINE_TITLES = {
    "straight": "straight ahead",
    "left": "45° left",
    "right": "45° right",
    "random_object": "an object at random",
    "side_word_line": "at the side word, frame-blind",
    "aim_at_target": "at the named object (oracle)",
}


def _probe_baselines(results: list[dict]) -> dict:
    """The probes' trivial baselines (:mod:`aqf.eval.probe_baselines`) of the first run that has them
    (runs scored on the same probe items share them); {} when none has."""
    return next((r["probes"]["baselines"] for r in results if (r.get("probes") or {}).get("baselines")), {})


def probe_baseline_table(results: list[dict]) -> str:
    """The probes' trivial baselines: one row per family, one column per baseline."""
    base = _probe_baselines(results)
    if not base:
        return ""
    names = [n for n in PROBE_BASELINE_TITLES if any(n in b["rates"] for b in base.values())]
    rows = [
        [PROBE_TITLES.get(fam, fam), *(pct(b["rates"].get(n)) for n in names), PROBE_BASELINE_TITLES[b["best_blind"]]]
        for fam, b in base.items()
    ]
    return markdown_table(["Family"] + [PROBE_BASELINE_TITLES[n] for n in names] + ["best instruction-blind"], rows)


def results_markdown(results: list[dict], title: str = "Evaluation results") -> str:
    """The whole Markdown report of tables."""
    parts = [f"# {title}", ""]
    models = ", ".join(
        f"**{r['model']}** (`{r.get('checkpoint', '?')}`, interface {r.get('interface')}, routing {r.get('routing')})"
        for r in results
    )
    parts += [
        f"Models: {models}.",
        "",
        "Rates are percentages with Wilson 95% intervals in brackets; means (collisions per episode, SPL, "
        'distance) carry percentile-bootstrap 95% intervals. "Given" columns feed the oracle labeler\'s '
        "instruction at every step instead of generating one.",
        "",
    ]
    cl = closed_loop_tables(results)
    if cl:
        ep = next((r.get("episodes_per_scenario") for r in results if r.get("episodes_per_scenario")), None)
        dom = next((r.get("domain") for r in results if r.get("domain")), None)
        parts += [
            f"## Closed loop ({ep} episodes per scenario, {dom} domain)",
            "",
            cl["percent"],
            "",
            "### Raw counts",
            "",
            cl["raw"],
            "",
            "### SPL, distance to goal, failures",
            "",
            cl["extended"],
            "",
        ]
    pt = probe_table(results)
    if pt:
        parts += [
            "## Fixed-instruction probes",
            "",
            "Each image-instruction pair sampled 8 times; correctness and collision over all samples, "
            "representative = the medoid sample of each pair; quality = smoothness in [0, 1].",
            "",
            pt,
            "",
        ]
    bt = probe_baseline_table(results)
    if bt:
        parts += [
            "### Probe baselines",
            "",
            "One chunk per pair at the robot's top speed, scored with the same rules: straight lines ahead, "
            "45° to a side, at each object in turn (an object at random), or at the named object (an oracle "
            "that knows the target); the first four ignore the instruction.",
            "",
            bt,
            "",
        ]
    return "\n".join(parts)


def results_csv(results: list[dict]) -> str:
    """Long format: model, section, mode, group, metric, value, lo, hi, k, n."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["model", "section", "mode", "group", "metric", "value", "lo", "hi", "k", "n"])
    for res in results:
        for mode, by_sc in res.get("closed_loop", {}).items():
            for sc, m in by_sc.items():
                for key, v in m.items():
                    if isinstance(v, dict):
                        w.writerow(
                            [
                                res["model"],
                                "closed_loop",
                                mode,
                                sc,
                                key,
                                v.get("value"),
                                v.get("lo"),
                                v.get("hi"),
                                v.get("k", v.get("total")),
                                v.get("n"),
                            ]
                        )
                    else:
                        w.writerow([res["model"], "closed_loop", mode, sc, key, v, "", "", "", ""])
        pr = res.get("probes")
        if pr:
            for fam, m in list(pr["families"].items()) + [("overall", pr["overall"])]:
                for key in ("correctness", "representative_correctness", "collision", "quality"):
                    v = m[key]
                    w.writerow(
                        [
                            res["model"],
                            "probes",
                            "given",
                            fam,
                            key,
                            v.get("value"),
                            v.get("lo"),
                            v.get("hi"),
                            v.get("k", v.get("total")),
                            v.get("n"),
                        ]
                    )
    for fam, b in _probe_baselines(results).items():
        for name, v in b["rates"].items():
            row = [v["value"], v["lo"], v["hi"], v["k"], v["n"]]
            w.writerow([f"Baseline: {name}", "probes", "given", fam, "correctness", *row])
    return buf.getvalue()
