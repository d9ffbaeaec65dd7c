"""The report's "what was run" sections: the setup (preset, scale, hardware, stage times, config)
and the backbone pretraining with its instruction competence."""

from __future__ import annotations

from aqf.eval.tables import markdown_table
from aqf.machine import hardware
from aqf.reproduce.report_format import SECTIONS, MarkdownDoc, format_seconds, json_or_none
from aqf.reproduce.study import Study
from aqf.typed_config import dump_yaml


def setup_section(doc: MarkdownDoc, study: Study, state: dict) -> None:
    cfg, rc = study.cfg, study.cfg.reproduce
    hw = hardware()
    stages = state.get("stages", {})
    total = sum(v.get("seconds", 0) for v in stages.values())
    runs = state.get("runs", [])
    if runs:  # studies of earlier releases recorded only the stages' own times
        jobs = max(r.get("jobs", 1) for r in runs)
        wall = (
            f"- **Wall time**: {format_seconds(sum(r.get('seconds', 0) for r in runs))} in "
            f"{len(runs)} run{'s' if len(runs) > 1 else ''} of `aqf reproduce` (set-up not included); "
            f"the stages' own times sum to {format_seconds(total)}"
            + (f" (up to {jobs} stages ran at once, `--jobs {jobs}`)." if jobs > 1 else ".")
        )
    else:
        wall = (
            f"- **Wall time of the stages**: {format_seconds(total)} in total "
            "(summed over runs of the study, set-up not included)."
        )
    doc.add(
        f"## 2. {SECTIONS[1]}",
        "",
        f"- **Preset**: `{cfg.preset}`"
        + (f" with overrides `{' '.join(study.overrides)}`" if study.overrides else "")
        + f"; seeds {study.seeds}"
        + (
            " (one training seed: no interval in this report includes the training-seed noise)"
            if len(study.seeds) == 1
            else ""
        )
        + "; "
        + ("full study (all routings and the AQF ablations)." if rc.full else "default study."),
        f"- **Hardware**: {hw['cpu']}, {hw['cores']} cores, {hw['memory_gib']} GiB; accelerator: {hw['accelerator']}; "
        f"Python {hw['python']}, torch {hw['torch']}.",
        wall,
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
            "backbone pretraining steps (vision tower / VL) and VL batch",
            f"{study.backbone_config().train.vision.steps_for(cfg.backbone.source)} / "
            + str(rc.backbone_steps if rc.backbone_steps is not None else cfg.train.backbone.steps)
            + f", batch {cfg.train.backbone.batch_size}"
            + (", tower frozen" if cfg.train.backbone.vision_lr_scale == 0 else ""),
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


def backbone_section(doc: MarkdownDoc, study: Study) -> None:
    doc.add(f"## 3. {SECTIONS[2]}", "")
    m = json_or_none(study.root / "backbone" / "metrics.json")
    if m is None:
        doc.add(f"No pretraining in this study: the backbone is `{study.backbone_source}` as it is.", "")
        return
    vision = m.get("vision")
    if vision:
        doc.add(vision_markdown(vision), "")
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


def _column_cell(vision: dict, split: str) -> str:
    trained, untrained = vision[split], vision["untrained_tower"][split]
    return f"{100 * trained['token_column_accuracy']:.1f}% ({100 * untrained['token_column_accuracy']:.1f}%)"


def _domains_phrase(vision: dict) -> str:
    """The tower's training domains as an adjective: ``train-domain``, or ``train- and
    randomized-domain`` for a tower that learnt from both (runs from before
    ``train.vision.domains`` learnt from the training domain only)."""
    domains = vision.get("training_domains", ["train"])
    return " and ".join([f"{d}-" for d in domains[:-1]] + [f"{domains[-1]}-domain"])


def vision_markdown(vision: dict) -> str:
    """Phase 1 of the pretraining: the vision tower's per-token category accuracy, trained and untrained
    (and, with the position target, how often a token's own column is read from it)."""
    columns = "token_column_accuracy" in vision["heldout"]
    rows = [
        [
            k,
            str(vision[k]["object_tokens"]),
            f"{100 * vision[k]['object_token_accuracy']:.1f}%",
            f"{100 * vision['untrained_tower'][k]['object_token_accuracy']:.1f}%",
            f"{100 * vision[k]['majority_category_baseline']:.1f}% ({vision['majority_category']})",
            f"{vision[k]['presence_f1']:.3f}",
        ]
        + ([_column_cell(vision, k)] if columns else [])
        for k in ("heldout", "shifted")
    ]
    return "\n".join(
        [
            f"Phase 1, the vision tower: {vision['steps']} steps in {vision['train_seconds']} s on "
            f"{vision['frames']['train']} rendered {_domains_phrase(vision)} frames; scored on frames of other scenes.",
            "",
            markdown_table(
                ["Frames", "Object tokens", "Category accuracy", "Untrained tower", "Majority category", "Presence F1"]
                + (["Own column (untrained)"] if columns else []),
                rows,
            ),
        ]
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
    evidence = [
        [k, group, str(g["rows"])]
        + [f"{100 * g[key]:.1f}%" for key in ("direction_accuracy", "perception_rule_accuracy")]
        + [f"{100 * g['majority_direction_baseline']:.1f}% ({g['majority_direction']})"]
        for k, m in instruction.items()
        for group, g in m.get("by_goal_evidence", {}).items()
    ]
    if evidence:
        parts += [
            "",
            "By what the frame shows of the goal (a perfect perceiver of it: stop when near, its side when"
            " visible, the most common direction when not in view):",
            "",
            markdown_table(
                ["Held-out split", "Goal", "Rows", "Direction accuracy", "Perfect perceiver", "Majority there"],
                evidence,
            ),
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
