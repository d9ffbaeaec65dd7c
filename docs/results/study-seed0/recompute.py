"""Rebuilds a finished study's report, ``claims.json`` and comparison tables from its saved
per-episode, per-step and per-sample results with the current statistics (no training, no
simulation), then prints each claim's verdict.

    python docs/results/study-seed0/recompute.py /work/runs/study60

The preset and overrides are the ones the study recorded (its ``study.json``).

The study's own evaluation folders are re-scored: ``results.json`` of every evaluation folder and
``compare.json`` of every seed are rewritten from ``episodes.json`` / ``steps.jsonl`` /
``probes/samples.jsonl``; the report stage's outputs (``report.md``, ``report.html``,
``report/policies.json``, ``claims.json``) are rewritten. Nothing else is touched.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def recompute(root: Path, preset: str, overrides: list[str]) -> dict:
    from aqf.eval.results import compare_runs, write_run_results
    from aqf.reproduce.pipeline import Study
    from aqf.reproduce.report import write_report

    study = Study.create(preset, root, overrides)
    for seed in study.seeds:
        runs = []
        for spec in study.evaluated():
            d = study.eval_dir(seed, spec)
            if (d / "eval.json").is_file():
                write_run_results(d)
                runs.append(d)
        for d in study.baseline_runs():
            write_run_results(d)
        if runs:
            compare_runs([str(r) for r in runs + study.baseline_runs()], study.compare_dir(seed))
    out = write_report(study)
    return json.loads(Path(out["claims"]).read_text())


def _short_baselines(rows: list[dict], pct: bool) -> str:
    """Each baseline's name and value once (the first interface's, for the analysis measures)."""
    seen, parts = set(), []
    for b in rows:
        name = b["name"].split(" (")[0]
        if name in seen or b.get("value") is None:
            continue
        seen.add(name)
        tag = " (privileged)" if b["kind"] == "privileged" else ""
        parts.append(f"{name}{tag} {100 * b['value']:.1f}%" if pct else f"{name}{tag} {b['value']:.3f}")
    return "; ".join(parts) or "–"


def readme_table(claims: dict) -> str:
    """The README's headline table from ``claims.json`` (every claim, its baselines beside it)."""
    from aqf.reproduce.claims import format_paper_pair, signed
    from aqf.reproduce.report_claims import _fmt

    out = [
        "| claim of the paper (metric) | paper DF / AQF | study DF | study AQF | AQF - DF | verdict | baselines |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in claims["claims"]:
        pct = c["key"] not in ("action_repr_cosine", "effective_rank", "boundary_share")
        row = {"paper": c["paper"], "percent": pct, "baselines": c["baselines"]}
        diff = {k: c[k] for k in ("value", "lo", "hi")} if c["value"] is not None else None
        cells = [
            c["metric"],
            format_paper_pair(row),
            _fmt(c["ours"]["direct_fusion"], pct),
            _fmt(c["ours"]["action_qformer"], pct),
            signed({k: (float("nan") if v is None else v) for k, v in diff.items()}, pct) if diff else "–",
            f"**{c['status']}**" if c["status"] in ("reproduced", "opposite") else c["status"],
            _short_baselines(c["baselines"], pct),
        ]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("study", type=Path, help="a finished study folder (aqf reproduce --out)")
    a = ap.parse_args()
    if not (a.study / "stages.json").is_file() or not (a.study / "study.json").is_file():
        raise SystemExit(f"{a.study} is not a study folder (no stages.json / study.json)")
    rec = json.loads((a.study / "study.json").read_text())
    claims = recompute(a.study, rec["preset"], list(rec.get("overrides") or []))
    print(readme_table(claims), end="\n\n")
    for c in claims["claims"]:
        f = lambda v: "-" if v is None else f"{v:+.4f}"  # noqa: E731
        how = f"({c['interval_method']}, {c['unit']})"
        print(f"{c['key']:24s} {c['status']:15s} AQF-DF {f(c['value'])} [{f(c['lo'])}, {f(c['hi'])}] {how}")


if __name__ == "__main__":
    main()
