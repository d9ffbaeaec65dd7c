"""``report.md`` and ``report.html`` of a study (the ``report`` stage of ``aqf reproduce``).

Everything is read back from the study folder (stage state, data cards, training metrics,
evaluation results, analysis.json), so the report can be rebuilt at any time. The Markdown links
its figures by relative path; the HTML is the same document rendered by Python-Markdown with every
image embedded as a data URI, so it is one self-contained file.
"""

from __future__ import annotations

from pathlib import Path

from aqf.eval.tables import SCENARIO_TITLES, closed_loop_tables, markdown_table, probe_table
from aqf.io import atomic_write_text
from aqf.reproduce import claims as C
from aqf.reproduce.aggregate import per_scenario_success, study_numbers
from aqf.reproduce.report_format import (
    MODEL_KEYS,
    SECTIONS,
    MarkdownDoc,
    format_value,
    json_or_none,
    render_html,
)
from aqf.reproduce.report_setup import backbone_section, setup_section
from aqf.reproduce.stages import read_state
from aqf.reproduce.study import Study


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


def _visual_source_phrase(source: str, bb) -> str:
    if source == "vision_encoder":
        return "the vision encoder's output"
    layer = bb.hidden_layer if bb.image_latent_layer is None else bb.image_latent_layer
    same = ", at the embedding layer the vision encoder's tokens themselves" if layer == 0 else ""
    return f"the image latent (the language model's hidden states at the image positions, layer {layer}{same})"


def _visual_sources(study: Study) -> str:
    """Which visual source each headline row's interface read (issue 18: DF's default is the image latent)."""
    p, bb = study.cfg.policy, study.cfg.backbone
    text = (
        f"Visual source of the headline rows: DF (`direct_fusion-full_update`) reads "
        f"{_visual_source_phrase(p.direct_fusion.visual_source, bb)}, AQF (`action_qformer-full_update`) "
        f"{_visual_source_phrase(p.action_qformer.visual_source, bb)}; the instruction side comes from layer "
        f"{bb.hidden_layer}."
    )
    extra = [s for s in study.specs if s.visual_source]
    if extra:
        text += (
            " Direct fusion also ran reading "
            + "; ".join(f"{_visual_source_phrase(s.visual_source, bb)} (`{s.name}`, in sections 4-6)" for s in extra)
            + "."
        )
    return text


def _competence(doc: MarkdownDoc, numbers_state: tuple[dict, dict]) -> None:
    """Beside the headline: whether the reference agents meet the prerequisite issues' bars."""
    from aqf.reproduce.report_policies import competence_rows

    rows = competence_rows(*numbers_state)
    doc.add(
        "**Is there something to inherit?** The reference agents (`action_update_blocked`: the backbone "
        "receives no action gradient) against the bars of the prerequisite issues (a backbone that generates "
        "grounded instructions; policies that follow the instruction given; their study-scale thresholds, measured "
        "on val and the probes):",
        "",
        markdown_table(
            ["bar", "threshold", "AQF reference", "", "DF reference", ""],
            rows,
        ),
        "",
    )


def _headline(doc: MarkdownDoc, rows: list[dict], numbers: dict, study: Study) -> None:
    from aqf.reproduce.report_claims import headline_section

    seeds = len(study.seeds)
    headline_section(
        doc,
        rows,
        numbers,
        [
            f"## 1. {SECTIONS[0]}",
            "",
            "Paper values are the paper's (Qwen2.5-VL-3B, Habitat training, real-robot closed loop); ours are "
            f"this study's (preset `{study.cfg.preset}`, MuJoCo, tiny in-project backbone; see DESIGN.md), "
            f"{seeds} training seed{'s' if seeds > 1 else ''}, pooled over the four scenarios. Every interval is "
            "at its unit of independence (listed under the table)"
            + (
                ", across seeds where there are two or more"
                if seeds > 1
                else "; with one seed there is no "
                "seed-level interval, so training-seed noise is not in any interval below"
            )
            + ".",
            "",
            _visual_sources(study),
            "",
        ],
    )


def study_claims(
    study: Study, results: dict[str, list[dict]] | None = None, analyses: list[dict] | None = None
) -> tuple[list[dict], dict]:
    """(claim rows of :func:`aqf.reproduce.claims.evaluate_claims`, :func:`study_numbers`) of a
    study, with the baselines measured on the same episodes, items and rows."""
    from aqf.eval.results import collect_results
    from aqf.reproduce.claim_baselines import claim_baselines

    results = _results(study) if results is None else results
    if analyses is None:
        analyses = [a for a in (json_or_none(study.analysis_dir(s) / "analysis.json") for s in study.seeds) if a]
    numbers = study_numbers(results)
    base_runs = [collect_results(d) for d in study.baseline_runs()]
    cl_base = base_runs[0].get("baselines", {}) if base_runs else {}
    probe_base = next(
        (r["probes"]["baselines"] for rs in results.values() for r in rs if (r.get("probes") or {}).get("baselines")),
        None,
    )
    rows = C.evaluate_claims(numbers, analyses, claim_baselines(cl_base, probe_base, analyses))
    return rows, numbers


def _training(doc: MarkdownDoc, study: Study, fig_dir: Path, policies: dict) -> None:
    from aqf.reproduce.report_figures import training_curves

    doc.add(f"## 4. {SECTIONS[3]}", "")
    rows, sep_rows = [], []
    for seed in study.seeds:
        for spec in study.specs:
            m = json_or_none(study.train_dir(seed, spec) / "metrics.json")
            if m is None:
                continue
            ol = m.get("open_loop", {})
            sep_rows += _separation_rows(spec.name, seed, ol.get("left_right"))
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
    if sep_rows:
        doc.add(
            "Left vs right on the same held-out val rows (labels: explicit sided motion instructions, given; "
            "the headline's cosine at Action Repr. is the analysis split's, section 7, a different row set): the "
            'paper\'s class-mean cosine, the cosine centred on the "move forward" rows (-1: opposite '
            "directions away from straight) and a cross-validated linear probe (chance 50%).",
            "",
            markdown_table(
                ["Run", "Seed", "Level", "Rows (left / right / forward)", "Cosine", "Centred cosine", "Probe"],
                sep_rows,
            ),
            "",
        )
    from aqf.reproduce.report_policies import POLICY_HEADER, policy_rows

    prow = policy_rows(policies)
    if prow:
        doc.add(
            f"Every policy with the labeled instruction given (seed {study.seeds[0]}): open loop on every "
            "held-out val row with motion (Wilson 95% intervals), beside always answering the training "
            "rows' majority direction; the left-right cosine at Action; the fixed-instruction probes "
            "(all samples; in brackets the best chunk that ignores the instruction, scored the same "
            "way). The same numbers, with steps and wall times, are in `report/policies.json`.",
            "",
            markdown_table(POLICY_HEADER, prow),
            "",
        )
    s0 = study.seeds[0]
    doc.figure(
        training_curves({s.name: study.train_dir(s0, s) for s in study.specs}, fig_dir / "training_curves.png"),
        f"Training curves (seed {s0}).",
    )


def _separation_rows(run: str, seed: int, sep: dict | None) -> list[list[str]]:
    """Rows of the open-loop left-right separation table for one run (none without the report)."""
    from aqf.analysis.report import LEVEL_TITLES, format_or_na

    if not sep:
        return []
    n = sep["rows"]
    counts = f"{n['left']} / {n['right']} / {n['neutral']}"
    return [
        [
            run,
            str(seed),
            LEVEL_TITLES[lv],
            counts,
            format_or_na(sep[lv]["cosine"], ".3f"),
            format_or_na(sep[lv].get("centred_cosine"), ".3f"),
            format_or_na(sep[lv].get("probe_accuracy"), ".1%"),
        ]
        for lv in LEVEL_TITLES
        if lv in sep
    ]


def _closed_loop(doc: MarkdownDoc, study: Study, results: dict[str, list[dict]], fig_dir: Path) -> None:
    from aqf.eval.results import collect_results
    from aqf.reproduce.report_figures import frame_strip, seed_success_bars

    doc.add(f"## 5. {SECTIONS[4]}", "")
    first = [v[0] for v in results.values() if v]
    if not first:
        doc.add("No closed-loop results.", "")
        return
    t = closed_loop_tables(first + [collect_results(d) for d in study.baseline_runs()])
    doc.add(
        f"Seed {study.seeds[0]}, {first[0].get('episodes_per_scenario')} episodes per scenario, "
        f"{first[0].get('domain')} domain. 95% intervals: task success Wilson over episodes; instruction "
        "direction, OOD and action direction (rates over correlated control steps) a cluster bootstrap over "
        "episodes; means a bootstrap over episodes.",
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
                    [m, mode, SCENARIO_TITLES.get(sc, sc), f"{r['k']}/{r['n']}", format_value(r, True)]
                    for sc, r in ps.items()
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


def _probes(doc: MarkdownDoc, study: Study, results: dict[str, list[dict]]) -> None:
    doc.add(f"## 6. {SECTIONS[5]}", "")
    first = [v[0] for v in results.values() if v]
    pt = probe_table(first)
    if pt:
        doc.add(
            "Every image-instruction item is sampled 8 times; rates are over all samples, with 95% intervals "
            "from a bootstrap over items (the samples of one item are not independent). *Correct and "
            "collision-free* also requires that the sample enters no forbidden region.",
            "",
        )
    doc.add(pt or "No probe results.", "")
    s0 = study.seeds[0]
    for spec in study.evaluated()[:2]:
        for png in sorted((study.eval_dir(s0, spec) / "figures").glob("probe_*_0.png")):
            doc.figure(png, f"Probe overlay of {spec.name}: {png.stem.removeprefix('probe_')}.")


def _analysis(doc: MarkdownDoc, study: Study, analyses: list[dict]) -> None:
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
        'Beside the paper\'s measures: the class-mean cosine centred on the "move forward" rows (-1: left and '
        "right move a representation in opposite directions away from straight) and the cross-validated "
        "accuracy of a linear left-vs-right probe (chance 50%).",
        "",
        t["distinction_probe"],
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
        *_estimates_table(analyses[0]),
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
        (
            "distinction_bars.png",
            "The left-right distinction: Fisher score, cosine, centred cosine and probe accuracy.",
        ),
        ("drift_scatter_cdf_spectrum.png", "Token drift: scatter, CDF and spectrum."),
        ("rewrite_share_and_dims.png", "Rewrite share by token group and per hidden dimension."),
        ("grad_norm_and_training.png", "Gradient norms and the distinction over training."),
        ("attention_stability.png", "Attention stability against the reference."),
    ):
        doc.figure(figs / name, cap)
    for png in sorted(figs.glob("attention_overlay_*_0.png")):
        doc.figure(png, f"Attention overlay ({png.stem.removeprefix('attention_overlay_')}).")


def _estimates_table(analysis: dict) -> list[str]:
    """The three measures the headline claims read, with their row-bootstrap intervals (lines)."""
    from aqf.reproduce.report_claims import _fmt

    est = analysis.get("estimates")
    if not est:
        return []
    titles = {
        "action_repr_cosine": "Left-right cosine at Action Repr.",
        "effective_rank": "Effective rank of the rewriting",
        "boundary_share": "Boundary-token share of the rewriting",
    }
    diff = est.get("differences", {}).get("action_qformer-direct_fusion", {})
    rows = [
        [
            t,
            _fmt(est["runs"].get("direct_fusion", {}).get(k), False),
            _fmt(est["runs"].get("action_qformer", {}).get(k), False),
            _fmt(diff.get(k), False),
        ]
        for k, t in titles.items()
    ]
    return [
        f"**The headline's analysis measures** on the same {est['rows']} left / right rows, 95% intervals from "
        f"{est['n_boot']} bootstrap resamples of the rows (within class; the difference paired: both interfaces "
        "saw the same rows):",
        "",
        markdown_table(["Measure", "DF full update", "AQF full update", "AQF - DF"], rows),
        "",
    ]


def summary_numbers(study: Study) -> dict:
    """The study's headline numbers per model (what the trackers receive)."""
    return study_numbers(_results(study))


def build_markdown(study: Study, policies: dict | None = None) -> str:
    """The report's Markdown; ``policies``: :func:`~aqf.reproduce.report_policies.policy_numbers`
    of the study when the caller already has it (read from the run folders otherwise)."""
    from aqf.reproduce.report_policies import policy_numbers

    state = read_state(study.root)
    policies = policy_numbers(study, state) if policies is None else policies
    fig_dir = study.root / "report" / "figures"
    results = _results(study)
    analyses = [a for a in (json_or_none(study.analysis_dir(s) / "analysis.json") for s in study.seeds) if a]
    rows, numbers = study_claims(study, results, analyses)
    doc = MarkdownDoc(study.root)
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
    _headline(doc, rows, numbers, study)
    _competence(doc, numbers_state=(policies, state))
    setup_section(doc, study, state)
    backbone_section(doc, study)
    _training(doc, study, fig_dir, policies)
    _closed_loop(doc, study, results, fig_dir)
    _probes(doc, study, results)
    _analysis(doc, study, analyses)
    from aqf.reproduce.sweep_report import sweep_section

    sweep_section(doc, study)
    return doc.text()


def write_report(study: Study) -> dict[str, Path]:
    from aqf.io import atomic_write_json
    from aqf.reproduce.report_claims import claims_json
    from aqf.reproduce.report_policies import policy_numbers

    numbers = policy_numbers(study)
    policies = atomic_write_json(study.root / "report" / "policies.json", numbers)
    rows, study_nums = study_claims(study)
    claims = atomic_write_json(study.root / "claims.json", claims_json(rows, study_nums, study.seeds, study.cfg.preset))
    md_text = build_markdown(study, numbers)
    md = atomic_write_text(study.root / "report.md", md_text)
    page = atomic_write_text(
        study.root / "report.html",
        render_html(md_text, study.root, f"Action QFormer reproduction ({study.cfg.preset})"),
    )
    return {"markdown": md, "html": page, "policies": policies, "claims": claims}


__all__ = ["SECTIONS", "build_markdown", "render_html", "study_claims", "summary_numbers", "write_report"]
