"""``results.json`` / ``results.csv`` / ``results.md`` and bar charts of one evaluation folder, and
``aqf eval compare`` over several."""

from __future__ import annotations

from pathlib import Path

from aqf.errors import AQFError
from aqf.eval.tables import PROBE_TITLES, SCENARIO_TITLES, results_csv, results_markdown
from aqf.io import atomic_write_json, atomic_write_text, ensure_writable_dir, read_json

RESULTS = "results.json"


def collect_results(out: Path) -> dict:
    """Recomputes every metric of an evaluation folder from its logs."""
    from aqf.eval.metrics import scenario_metrics
    from aqf.io import read_jsonl

    ident = read_json(out / "eval.json")
    res = {
        "model": ident["model"],
        "checkpoint": ident["checkpoint"],
        "interface": ident["interface"],
        "routing": ident["routing"],
        "checkpoint_step": ident.get("checkpoint_step"),
        "closed_loop": {},
    }
    cl = out / "closed_loop"
    timing = {}
    for mode in ("generated", "given"):
        for d in sorted((cl / mode).glob("*/episodes.json")) if (cl / mode).is_dir() else []:
            sc = d.parent.name
            eps = read_json(d)["episodes"]
            steps = read_jsonl(d.parent / "steps.jsonl")
            res["closed_loop"].setdefault(mode, {})[sc] = scenario_metrics(eps, steps)
            res["episodes_per_scenario"] = len(eps)
            t = d.parent / "timings.json"
            if t.is_file():
                timing[f"{mode}/{sc}"] = read_json(t)
    base = cl / "baselines"
    for bdir in sorted(base.iterdir()) if base.is_dir() else []:
        for d in sorted(bdir.glob("*/*/episodes.json")):
            meta = read_json(d)
            name = (meta["episodes"][0].get("agent") if meta["episodes"] else None) or bdir.name.replace("_", " ")
            res.setdefault("baselines", {}).setdefault(name, {}).setdefault(d.parent.parent.name, {})[d.parent.name] = (
                scenario_metrics(meta["episodes"], read_jsonl(d.parent / "steps.jsonl"))
            )
            res.setdefault("episodes_per_scenario", len(meta["episodes"]))
    order = list(SCENARIO_TITLES)
    for mode in res["closed_loop"]:
        res["closed_loop"][mode] = dict(
            sorted(res["closed_loop"][mode].items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else 99)
        )
    if timing:
        steps = sum(t["control_steps"] for t in timing.values())
        secs = sum(t["seconds"] for t in timing.values())
        res["timing"] = {
            "control_steps": steps,
            "seconds": round(secs, 2),
            "control_steps_per_s": round(steps / secs, 2) if secs else None,
        }
    ep_dir = cl / "episodes"
    if ep_dir.is_dir():
        from aqf.sim.episodes import load_episodes

        first = next(iter(sorted(ep_dir.glob("*.json.gz"))), None)
        if first is not None:
            res["domain"] = load_episodes(first).episodes[0].domain
    pm = out / "probes" / "metrics.json"
    if pm.is_file():
        res["probes"] = read_json(pm)
    return res


def bar_charts(results: list[dict], fig_dir: Path, prefix: str = "") -> list[Path]:
    """Bar charts with 95% intervals: closed-loop success (both modes), instruction-side and
    action-side rates per scenario, probe correctness per family; one series per model."""
    from aqf.eval.figures import bar_chart
    from aqf.eval.tables import with_baselines

    results = with_baselines(results)
    paths = []
    scen = []
    for r in results:
        for mode in r.get("closed_loop", {}).values():
            scen += [s for s in mode if s not in scen]
    titles = [SCENARIO_TITLES.get(s, s) for s in scen]
    charts = [
        ("success", "generated", "Task success (generated instructions)"),
        ("success", "given", "Task success (given instructions)"),
        ("instruction_direction", "generated", "Instruction direction correctness"),
        ("instruction_ood", "generated", "Instruction OOD rate"),
        ("action_direction", "generated", "Action direction correctness"),
    ]
    for metric, mode, title in charts:
        series = {
            r["model"]: [r.get("closed_loop", {}).get(mode, {}).get(s, {}).get(metric) for s in scen] for r in results
        }
        if scen and any(c for v in series.values() for c in v):
            paths.append(bar_chart(titles, series, title, "%", fig_dir / f"{prefix}bars_{metric}_{mode}.png"))
    fams = []
    for r in results:
        fams += [f for f in r.get("probes", {}).get("families", {}) if f not in fams]
    if fams:
        for metric, title in (("correctness", "Fixed-instruction correctness"), ("collision", "Probe collision rate")):
            series = {
                r["model"]: [r.get("probes", {}).get("families", {}).get(f, {}).get(metric) for f in fams]
                + [r.get("probes", {}).get("overall", {}).get(metric)]
                for r in results
            }
            paths.append(
                bar_chart(
                    [PROBE_TITLES[f] for f in fams] + ["Overall"],
                    series,
                    title,
                    "%",
                    fig_dir / f"{prefix}bars_probe_{metric}.png",
                )
            )
    return paths


def write_run_results(out: Path) -> dict:
    res = collect_results(out)
    atomic_write_json(out / RESULTS, res)
    atomic_write_text(out / "results.csv", results_csv([res]))
    figs = bar_charts([res], out / "figures")
    md = results_markdown([res], f"Evaluation of {res['model']}")
    md += "\n## Figures\n\n" + "\n".join(f"![{p.stem}](figures/{p.name})" for p in figs) + "\n"
    others = (
        sorted(p.name for p in (out / "figures").glob("*") if p.suffix in (".png", ".gif") and p not in figs)
        if (out / "figures").is_dir()
        else []
    )
    if others:
        md += "\n" + "\n".join(f"- [{n}](figures/{n})" for n in others) + "\n"
    if res.get("timing"):
        t = res["timing"]
        md += (
            f"\nClosed-loop throughput: {t['control_steps']} control steps in {t['seconds']} s "
            f"({t['control_steps_per_s']} steps/s, this machine, including rendering and the oracle labeler).\n"
        )
    atomic_write_text(out / "results.md", md)
    return res


def compare_runs(runs: list[str], out: str | Path) -> dict:
    """Side-by-side tables and bar charts of several evaluation folders."""
    if len(runs) < 1:
        raise AQFError("aqf eval compare needs at least one evaluation folder")
    results = []
    for r in runs:
        p = Path(r)
        if not (p / "eval.json").is_file():
            raise AQFError(
                f"'{p}' is not an evaluation folder (no eval.json; make one with `aqf eval closed-loop` "
                "or `aqf eval probes`)"
            )
        results.append(collect_results(p))
    names = [r["model"] for r in results]
    for i, n in enumerate(names):  # two runs of the same model: tell them apart
        if names.count(n) > 1:
            results[i]["model"] = f"{n} #{i + 1} ({Path(runs[i]).name})"
    out = ensure_writable_dir(out)
    combined = {"runs": [str(Path(r).resolve()) for r in runs], "results": results}
    atomic_write_json(out / "compare.json", combined)
    atomic_write_text(out / "compare.csv", results_csv(results))
    figs = bar_charts(results, out / "figures", "compare_")
    md = results_markdown(results, "Comparison")
    md += "\n## Figures\n\n" + "\n".join(f"![{p.stem}](figures/{p.name})" for p in figs) + "\n"
    atomic_write_text(out / "compare.md", md)
    return combined
