"""``report.md`` and ``report.html`` of a study (the ``report`` stage of ``aqf reproduce``).

Everything is read back from the study folder (stage state, data cards, training metrics,
evaluation results, analysis.json), so the report can be rebuilt at any time. The Markdown links
its figures by relative path; the HTML is the same document rendered by Python-Markdown with every
image embedded as a data URI, so it is one self-contained file.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
from pathlib import Path

from aqf.eval.tables import SCENARIO_TITLES, closed_loop_tables, markdown_table, probe_table
from aqf.io import atomic_write_text
from aqf.machine import hardware
from aqf.reproduce import claims as C
from aqf.reproduce.aggregate import per_scenario_success, study_numbers
from aqf.reproduce.stages import read_state
from aqf.reproduce.study import Study
from aqf.typed_config import dump_yaml

SECTIONS = (
    "Headline: ours against the paper",
    "Setup",
    "Backbone pretraining",
    "Policy training",
    "Closed-loop evaluation",
    "Fixed-instruction probes",
    "Mechanistic analysis",
)
MODEL_KEYS = {"direct_fusion-full_update": "direct_fusion", "action_qformer-full_update": "action_qformer"}


def _json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600} h {s % 3600 // 60:02d} min" if s >= 3600 else f"{s // 60} min {s % 60:02d} s"


def _val(x: dict | None, percent: bool) -> str:
    if x is None:
        return "–"
    if percent:
        s = x.get("seed") if x.get("seed", {}).get("seeds", 0) >= 2 else x
        base = f"{100 * x['value']:.1f}%"
        if s.get("lo") is None or s["lo"] != s["lo"]:
            return base
        tag = " (seeds)" if s is not x else ""
        return f"{base} [{100 * s['lo']:.1f}, {100 * s['hi']:.1f}]{tag}"
    base = f"{x['value']:.3f}"
    return base if x.get("lo") != x.get("lo") or x.get("lo") is None else f"{base} [{x['lo']:.3f}, {x['hi']:.3f}]"


def _paper(v: float, percent: bool) -> str:
    return f"{100 * v:.1f}%" if percent else f"{v:.3f}"


class _Doc:
    """Markdown under construction, with the figures it references (relative to the study root)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.lines: list[str] = []

    def add(self, *lines: str) -> None:
        self.lines.extend(lines)

    def figure(self, path: Path | None, caption: str) -> None:
        if path is not None and Path(path).is_file():
            rel = os.path.relpath(path, self.root)
            self.add(f"![{caption}]({rel})", "", f"*{caption}*", "")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def _results(study: Study) -> dict[str, list[dict]]:
    """Model name -> per-seed evaluation results (seeds without results are left out)."""
    from aqf.eval.results import collect_results

    out: dict[str, list[dict]] = {}
    for spec in study.evaluated():
        key = MODEL_KEYS.get(spec.name, spec.name)
        for seed in study.seeds:
            d = study.eval_dir(seed, spec)
            if (d / "eval.json").is_file():
                out.setdefault(key, []).append(collect_results(d))
    return out


def _headline(doc: _Doc, rows: list[dict], study: Study) -> None:
    doc.add(
        f"## 1. {SECTIONS[0]}",
        "",
        "Paper values are the paper's (Qwen2.5-VL-3B, Habitat training, real-robot closed loop); ours are this "
        f"study's (preset `{study.cfg.preset}`, MuJoCo, tiny in-project backbone; see DESIGN.md). Rates are pooled "
        "over the four scenarios with a Wilson 95% interval"
        + (" or, marked *(seeds)*, the Student-t 95% interval across seeds" if len(study.seeds) > 1 else "")
        + ". A claim counts as reproduced only when our difference has the paper's sign and the intervals do not "
        "overlap.",
        "",
    )
    table = [
        [
            r["statement"],
            r["metric"],
            _paper(r["paper"]["direct_fusion"], r["percent"]),
            _paper(r["paper"]["action_qformer"], r["percent"]),
            _val(r["ours"]["direct_fusion"], r["percent"]),
            _val(r["ours"]["action_qformer"], r["percent"]),
            f"**{r['status']}**",
        ]
        for r in rows
    ]
    doc.add(markdown_table(["Claim", "Metric", "Paper DF", "Paper AQF", "Ours DF", "Ours AQF", "Status"], table), "")
    by = {
        s: [r for r in rows if r["status"] == s]
        for s in (C.STATUS_REPRODUCED, C.STATUS_DIRECTION, C.STATUS_DIRECTION_NO_CI, C.STATUS_NOT, C.STATUS_MISSING)
    }
    names = lambda rs: "; ".join(r["metric"] for r in rs) or "none"  # noqa: E731
    doc.add(
        f"**Plain statement.** At the `{study.cfg.preset}` scale, reproduced (paper's direction, separated "
        f"intervals): {names(by[C.STATUS_REPRODUCED])}. Same direction but not separated: "
        f"{names(by[C.STATUS_DIRECTION])}. Same direction, without an interval to test: "
        f"{names(by[C.STATUS_DIRECTION_NO_CI])}. Not reproduced: {names(by[C.STATUS_NOT])}."
        + (f" Not measured: {names(by[C.STATUS_MISSING])}." if by[C.STATUS_MISSING] else ""),
        "",
    )


def _setup(doc: _Doc, study: Study, state: dict) -> None:
    cfg, rc = study.cfg, study.cfg.reproduce
    hw = hardware()
    stages = state.get("stages", {})
    total = sum(v.get("seconds", 0) for v in stages.values())
    doc.add(
        f"## 2. {SECTIONS[1]}",
        "",
        f"- **Preset**: `{cfg.preset}`"
        + (f" with overrides `{' '.join(study.overrides)}`" if study.overrides else "")
        + f"; seeds {study.seeds}; "
        + ("full study (all routings and the AQF ablations)." if rc.full else "default study."),
        f"- **Hardware**: {hw['cpu']}, {hw['cores']} cores, {hw['memory_gib']} GiB; accelerator: {hw['accelerator']}; "
        f"Python {hw['python']}, torch {hw['torch']}.",
        f"- **Wall time of the stages**: {_fmt_s(total)} in total "
        "(summed over runs of the study, set-up not included).",
        "",
    )
    ev = study.policy_config(study.seeds[0], study.specs[0])
    tp = ev.train.policy
    from aqf.config import AQFConfig
    from aqf.typed_config import apply_overrides, from_dict, to_dict

    evc = from_dict(AQFConfig, apply_overrides(to_dict(ev), study.eval_overrides())).eval
    rows = [
        ["camera", f"{cfg.sim.camera.width}x{cfg.sim.camera.height}"],
        ["backbone", f"{cfg.backbone.source} (max_pixels {cfg.backbone.max_pixels})"],
        [
            "backbone pretraining steps",
            str(rc.backbone_steps if rc.backbone_steps is not None else cfg.train.backbone.steps),
        ],
        [
            "policy steps / batch (per device x accumulation)",
            f"{tp.steps} / " + ", ".join(f"{k} {v[0]}x{v[1]}" for k, v in tp.batch_setup.items()),
        ],
        [
            "interfaces",
            f"DF d={cfg.policy.direct_fusion.d_model} x{cfg.policy.direct_fusion.num_layers}; AQF "
            f"d={cfg.policy.action_qformer.d_model} x{cfg.policy.action_qformer.num_layers}, "
            f"{cfg.policy.action_qformer.num_queries} queries",
        ],
        [
            "diffusion head",
            f"{cfg.policy.head.sampler}, {cfg.policy.head.inference_steps} steps, "
            f"{cfg.policy.head.num_samples} samples, horizon {cfg.policy.head.horizon}",
        ],
        [
            "closed loop",
            f"{evc.closed_loop.episodes} episodes per scenario, {evc.closed_loop.domain} domain, at most "
            f"{evc.closed_loop.max_control_steps} control steps",
        ],
        ["probes", f"{evc.probes.views} views x scene seeds {evc.probes.scene_seeds} x domains {evc.probes.domains}"],
        ["analysis split", rc.analysis_split],
    ]
    doc.add("### Configuration", "", markdown_table(["Setting", "Value"], rows), "")
    for note in rc.notes:
        doc.add(f"- {note}")
    doc.add("", "### Data", "")
    drows = []
    for split in ("train", "val", "shifted"):
        s = stages.get(f"data/{split}", {}).get("summary") or {}
        if s:
            top = ", ".join(f"{k} {v}" for k, v in sorted(s["template"].items(), key=lambda kv: -kv[1])[:4])
            dirs = ", ".join(f"{k} {v}" for k, v in sorted(s["direction"].items(), key=lambda kv: -kv[1]))
            drows.append(
                [
                    split,
                    str(s["episodes"]),
                    str(s["scenes"]),
                    str(s["rows"]),
                    top,
                    dirs,
                    f"[card](data/{split}/README.md)",
                ]
            )
    doc.add(
        markdown_table(["Split", "Episodes", "Scenes", "Samples", "Top templates", "Directions", "Card"], drows), ""
    )
    doc.add("### Wall time per stage", "")
    doc.add(
        markdown_table(
            ["Stage", "Seconds", "Finished (UTC)"],
            [[v.get("title", k), f"{v.get('seconds', 0):.1f}", v.get("finished", "")] for k, v in stages.items()],
        ),
        "",
    )
    doc.add(
        "<details><summary>Resolved configuration (YAML)</summary>",
        "",
        "```yaml",
        dump_yaml(cfg).rstrip(),
        "```",
        "",
        "</details>",
        "",
    )


def _backbone(doc: _Doc, study: Study) -> None:
    doc.add(f"## 3. {SECTIONS[2]}", "")
    m = _json(study.root / "backbone" / "metrics.json")
    if m is None:
        doc.add(f"No pretraining in this study: the backbone is `{study.backbone_source}` as it is.", "")
        return
    doc.add(
        f"{m['steps']} steps in {m['train_seconds']} s on {m['train_rows']} rows, final loss {m['train_loss']:.3f}.", ""
    )
    doc.add(
        markdown_table(
            ["Held-out images", "Rows", "Grounding accuracy", "Majority answer", "Instruction OOD"],
            [
                [
                    k,
                    str(e["rows"]),
                    f"{100 * e['grounding_accuracy']:.1f}%",
                    f"{100 * e['grounding_majority_baseline']:.1f}%",
                    f"{100 * e['instruction_ood_rate']:.1f}%",
                ]
                for k, e in m["eval"].items()
            ],
        ),
        "",
    )
    if m.get("instruction"):
        doc.add(
            "Instruction competence: greedy instructions for held-out frames, their direction (object templates "
            "resolved through the frame's visible objects) against the label's. *Majority* always answers the most "
            'common label direction; *name the goal* always says "move towards the {goal}" (it reads only the '
            "task, but its direction comes from the frame).",
            "",
            competence_markdown(m["instruction"]),
            "",
        )


def competence_markdown(instruction: dict) -> str:
    """The competence table (one row per held-out split) and each split's confusion matrix."""
    from aqf.data.semantics import DIRECTIONS

    rows = [
        [
            k,
            str(m["rows"]),
            f"{100 * m['direction_accuracy']:.1f}%",
            f"{100 * m['majority_direction_baseline']:.1f}% ({m['majority_direction']})",
            f"{100 * m.get('name_the_goal_baseline', float('nan')):.1f}%",
            f"{100 * m['ood_rate']:.1f}%",
            f"{100 * m['unresolved_rate']:.1f}%",
        ]
        for k, m in instruction.items()
    ]
    parts = [
        markdown_table(
            [
                "Held-out split",
                "Rows",
                "Direction accuracy",
                "Majority direction",
                "Name the goal",
                "OOD",
                "Unresolved",
            ],
            rows,
        )
    ]
    for k, m in instruction.items():
        cols = list(DIRECTIONS) + ["none"]
        conf = [
            [d] + [str(m["confusion"][d].get(c, 0)) for c in cols]
            for d in m["confusion"]
            if sum(m["confusion"][d].values())
        ]
        parts += [
            "",
            f"Confusion, {k} (rows: label direction; columns: generated):",
            "",
            markdown_table(["label \\ generated"] + cols, conf),
        ]
    return "\n".join(parts)


def _training(doc: _Doc, study: Study, fig_dir: Path) -> None:
    from aqf.reproduce.report_figures import training_curves

    doc.add(f"## 4. {SECTIONS[3]}", "")
    rows = []
    for seed in study.seeds:
        for spec in study.specs:
            m = _json(study.train_dir(seed, spec) / "metrics.json")
            if m is None:
                continue
            ol = m.get("open_loop", {})
            rows.append(
                [
                    spec.name,
                    str(seed),
                    str(m["steps"]),
                    f"{m['train_seconds']}",
                    f"{m['train_loss']:.3f}",
                    f"{ol.get('ade_m', float('nan')):.3f}",
                    f"{ol.get('mean_chunk_baseline_ade_m', float('nan')):.3f}",
                    f"{100 * ol.get('direction_agreement', float('nan')):.1f}%",
                ]
            )
    doc.add(
        "Open-loop numbers are on the held-out val split (medoid of 8 samples).",
        "",
        markdown_table(
            [
                "Run",
                "Seed",
                "Steps",
                "Train s",
                "Final loss",
                "Open-loop ADE (m)",
                "Mean-chunk ADE (m)",
                "Direction agreement",
            ],
            rows,
        ),
        "",
    )
    s0 = study.seeds[0]
    doc.figure(
        training_curves({s.name: study.train_dir(s0, s) for s in study.specs}, fig_dir / "training_curves.png"),
        f"Training curves (seed {s0}).",
    )


def _closed_loop(doc: _Doc, study: Study, results: dict[str, list[dict]], fig_dir: Path) -> None:
    from aqf.reproduce.report_figures import frame_strip, seed_success_bars

    doc.add(f"## 5. {SECTIONS[4]}", "")
    first = [v[0] for v in results.values() if v]
    if not first:
        doc.add("No closed-loop results.", "")
        return
    t = closed_loop_tables(first)
    doc.add(
        f"Seed {study.seeds[0]}, {first[0].get('episodes_per_scenario')} episodes per scenario, "
        f"{first[0].get('domain')} domain. Rates with Wilson 95% intervals, means with bootstrap intervals.",
        "",
        t["percent"],
        "",
        "**Raw counts**",
        "",
        t["raw"],
        "",
        "**SPL, distance to goal, failures**",
        "",
        t["extended"],
        "",
    )
    if len(study.seeds) > 1:
        rows = []
        for mode in ("generated", "given"):
            per_model = {}
            for m, rs in results.items():
                ps = per_scenario_success(rs, mode)
                per_model[m] = {SCENARIO_TITLES.get(k, k): v for k, v in ps.items()}
                rows += [
                    [m, mode, SCENARIO_TITLES.get(sc, sc), f"{r['k']}/{r['n']}", _val(r, True)] for sc, r in ps.items()
                ]
            doc.figure(
                seed_success_bars(per_model, mode, fig_dir / f"seed_success_{mode}.png"),
                f"Task success with {mode} instructions across seeds.",
            )
        doc.add(
            f"**Across {len(study.seeds)} seeds** (pooled counts; mean over seeds with the Student-t 95% interval):",
            "",
            markdown_table(["Model", "Instructions", "Scenario", "Successes", "Success"], rows),
            "",
        )
    s0 = study.seeds[0]
    cmp_fig = study.compare_dir(s0) / "figures"
    for name in (
        "compare_bars_success_generated.png",
        "compare_bars_success_given.png",
        "compare_bars_instruction_ood_generated.png",
    ):
        doc.figure(
            cmp_fig / name,
            name.removeprefix("compare_bars_").removesuffix(".png").replace("_", " ").capitalize() + f" (seed {s0}).",
        )
    n = study.cfg.reproduce.report_figures
    for spec in study.evaluated()[:2]:
        figs = study.eval_dir(s0, spec) / "figures"
        gifs = [g for mode in ("generated", "given") for g in sorted(figs.glob(f"rollout_{mode}_*.gif"))[:n]]
        for gif in gifs:
            doc.figure(
                frame_strip(gif, fig_dir / f"frames_{spec.name}_{gif.stem}.png"),
                f"Rollout frames of {spec.name}: {gif.stem.removeprefix('rollout_')} "
                "(in time order, left to right and top to bottom).",
            )
        for png in sorted(figs.glob("overlay_*.png"))[:n]:
            doc.figure(
                png,
                f"Trajectory overlay of {spec.name}, {png.stem.removeprefix('overlay_')}: samples thin, medoid "
                "bold; first person (left) and top down (right).",
            )


def _probes(doc: _Doc, study: Study, results: dict[str, list[dict]]) -> None:
    doc.add(f"## 6. {SECTIONS[5]}", "")
    first = [v[0] for v in results.values() if v]
    pt = probe_table(first)
    doc.add(pt or "No probe results.", "")
    s0 = study.seeds[0]
    for spec in study.evaluated()[:2]:
        for png in sorted((study.eval_dir(s0, spec) / "figures").glob("probe_*_0.png")):
            doc.figure(png, f"Probe overlay of {spec.name}: {png.stem.removeprefix('probe_')}.")


def _analysis(doc: _Doc, study: Study, analyses: list[dict]) -> None:
    from aqf.analysis.report import tables

    doc.add(f"## 7. {SECTIONS[6]}", "")
    if not analyses:
        doc.add("No analysis results.", "")
        return
    s0 = study.seeds[0]
    t = tables(analyses[0])
    doc.add(
        f"Seed {s0}; each interface against its own `action_update_blocked` reference on the "
        f"`{study.cfg.reproduce.analysis_split}` split ({analyses[0]['rows']}).",
        "",
        "**Left-right distinction** (cosine of class means, lower = clearer; trace Fisher score, higher = clearer)",
        "",
        t["distinction"],
        "",
        "**Token-level rewriting**",
        "",
        t["tokenwise"],
        "",
        "**Rewriting subspace**",
        "",
        t["subspace"],
        "",
        "**Rewrite share by token group**",
        "",
        t["rewrite_share"],
        "",
        "**Attention stability of the target-noun tokens**",
        "",
        t["attention"],
        "",
        "**Backbone gradient norm of the action loss**",
        "",
        t["grad_norm"],
        "",
    )
    figs = study.analysis_dir(s0) / "figures"
    for name, cap in (
        ("distinction_bars.png", "Fisher score and cosine of the left-right distinction."),
        ("drift_scatter_cdf_spectrum.png", "Token drift: scatter, CDF and spectrum."),
        ("rewrite_share_and_dims.png", "Rewrite share by token group and per hidden dimension."),
        ("grad_norm_and_training.png", "Gradient norms and the distinction over training."),
        ("attention_stability.png", "Attention stability against the reference."),
    ):
        doc.figure(figs / name, cap)
    for png in sorted(figs.glob("attention_overlay_*_0.png")):
        doc.figure(png, f"Attention overlay ({png.stem.removeprefix('attention_overlay_')}).")


def summary_numbers(study: Study) -> dict:
    """The study's headline numbers per model (what the trackers receive)."""
    return study_numbers(_results(study))


def build_markdown(study: Study) -> str:
    state = read_state(study.root)
    fig_dir = study.root / "report" / "figures"
    results = _results(study)
    analyses = [a for a in (_json(study.analysis_dir(s) / "analysis.json") for s in study.seeds) if a]
    rows = C.evaluate_claims(study_numbers(results), analyses)
    doc = _Doc(study.root)
    from aqf.model.checkpoint import code_version

    cv = code_version()
    doc.add(
        f"# Action QFormer reproduction report — preset `{study.cfg.preset}`",
        "",
        f"Produced by `aqf reproduce --preset {study.cfg.preset}` (aqf {cv['package']}, commit "
        f"`{(cv['commit'] or 'unknown')[:10]}`{' with local changes' if cv['dirty'] else ''}). "
        f"This report was produced by the **{study.cfg.preset}** preset; its scale is stated in *Setup*.",
        "",
    )
    _headline(doc, rows, study)
    _setup(doc, study, state)
    _backbone(doc, study)
    _training(doc, study, fig_dir)
    _closed_loop(doc, study, results, fig_dir)
    _probes(doc, study, results)
    _analysis(doc, study, analyses)
    return doc.text()


_IMG = re.compile(r'<img alt="([^"]*)" src="([^"]+)"\s*/?>')
_CSS = """body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;
color:#222;line-height:1.45}table{border-collapse:collapse;margin:0.6em 0;font-size:0.85em}th,td{border:1px solid #ccc;
padding:3px 7px;text-align:left}th{background:#f2f2f2}img{max-width:100%;border:1px solid #ddd}code{background:#f5f5f5;
padding:0 3px}pre{background:#f5f5f5;padding:0.6em;overflow-x:auto;font-size:0.8em}h2{border-bottom:1px solid #ddd}"""


def render_html(md_text: str, root: Path, title: str) -> str:
    """Python-Markdown rendering of the report with every local image embedded (self-contained)."""
    import markdown

    body = markdown.markdown(md_text, extensions=["tables", "fenced_code", "md_in_html"])

    def embed(m: re.Match) -> str:
        alt, src = m.group(1), m.group(2)
        p = root / src
        if not p.is_file():
            return f"<em>(missing figure {html.escape(src)})</em>"
        mime = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg"}.get(p.suffix.lower(), "image/png")
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        return f'<img alt="{alt}" src="data:{mime};base64,{data}">'

    body = _IMG.sub(embed, body)
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{_CSS}</style></head><body>\n{body}\n</body></html>\n"
    )


def write_report(study: Study) -> dict[str, Path]:
    md_text = build_markdown(study)
    md = atomic_write_text(study.root / "report.md", md_text)
    page = atomic_write_text(
        study.root / "report.html",
        render_html(md_text, study.root, f"Action QFormer reproduction ({study.cfg.preset})"),
    )
    return {"markdown": md, "html": page}


__all__ = ["SECTIONS", "build_markdown", "render_html", "summary_numbers", "write_report"]
