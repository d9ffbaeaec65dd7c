"""Every policy of a study with the given instruction: its open-loop numbers on the held-out val
split beside the trivial baselines, its left-right separation and its fixed-instruction probes
(``report/policies.json`` and the report's policy table).

The open-loop numbers come from the ``open_loop`` stage's report on every val row
(``seedS/eval/RUN/open_loop-val.json``, :mod:`aqf.eval.open_loop_report`); a study from before that
stage falls back to the training run's report on its first ``train.policy.eval_rows`` rows, and
``val.source`` says which. Keys: ``reference`` (the Action QFormer under ``action_update_blocked``),
``df_reference``, ``df_full``, ``aqf_full``; other runs (routing sweep, ablations) by run name."""

from __future__ import annotations

from aqf.reproduce.report_format import json_or_none
from aqf.reproduce.stages import read_state
from aqf.reproduce.study import RunSpec, Study

POLICY_KEYS = {
    "action_qformer-action_update_blocked": "reference",
    "direct_fusion-action_update_blocked": "df_reference",
    "direct_fusion-full_update": "df_full",
    "action_qformer-full_update": "aqf_full",
}
VAL_KEYS = (
    "rows",
    "rows_with_motion",
    "direction_agreement",
    "direction_agreement_interval",
    "majority_direction",
    "majority_direction_baseline_interval",
    "ade_m",
    "fde_m",
    "min_ade_m",
    "mean_chunk_baseline_ade_m",
    "direction_agreement_by_template",
)


def _open_loop(study: Study, seed: int, spec: RunSpec, train: dict) -> tuple[dict | None, str]:
    rep = json_or_none(study.eval_dir(seed, spec) / f"open_loop-{study.data('val').name}.json")
    if rep is not None:
        return rep["open_loop"], "every val row (open_loop stage, aqf eval open-loop)"
    ol = train.get("open_loop")
    if ol:
        return ol, f"the first {ol.get('rows')} val rows (aqf train policy's report)"
    return None, ""


def policy_entry(study: Study, seed: int, spec: RunSpec, state: dict | None = None) -> dict | None:
    """One run's numbers (None before it has trained); ``state``: the study's ``stages.json``
    content when the caller has read it."""
    train = json_or_none(study.train_dir(seed, spec) / "metrics.json")
    if train is None:
        return None
    stages = (read_state(study.root) if state is None else state).get("stages", {})
    ol, source = _open_loop(study, seed, spec, train)
    entry: dict = {
        "run": spec.name,
        "interface": spec.interface,
        "routing": spec.routing,
        "ablation": spec.ablation,
        "seed": seed,
        "steps": train.get("steps"),
        "effective_batch": train.get("effective_batch"),
        "train_seconds": train.get("train_seconds"),
        "seconds": {  # wall seconds of the run's stages (train, open_loop, closed_loop, probes)
            k.split("/")[0]: v.get("seconds")
            for k, v in stages.items()
            if k.endswith(f"/seed{seed}/{spec.name}") and v.get("complete")
        },
    }
    if ol is not None:
        val = {k: ol[k] for k in VAL_KEYS if k in ol}
        val["majority_direction_baseline"] = ol.get("majority_direction_baseline_agreement")
        val["source"] = source
        entry["val"] = val
        lr = ol.get("left_right") or {}
        act = lr.get("action") or {}
        entry["lr_cosine_action"] = act.get("cosine")
        entry["lr_centred_cosine_action"] = act.get("centred_cosine")
        entry["lr_probe_action"] = act.get("probe_accuracy")
        entry["left_right"] = lr
    pr = json_or_none(study.eval_dir(seed, spec) / "probes" / "metrics.json")
    if pr is not None:
        fams = pr.get("families", {})
        entry["probes"] = {f: v["correctness"]["value"] for f, v in fams.items()}
        entry["probes"]["all"] = pr["overall"]["correctness"]["value"]
        entry["probe_intervals"] = {  # without the per-item counts (probes/metrics.json keeps them)
            f: {k: x for k, x in v["correctness"].items() if k != "clusters"} for f, v in fams.items()
        }
        entry["probes_collision_free"] = {
            f: v["correct_collision_free"]["value"] for f, v in fams.items() if "correct_collision_free" in v
        }
        if "correct_collision_free" in pr["overall"]:
            entry["probes_collision_free"]["all"] = pr["overall"]["correct_collision_free"]["value"]
        if pr.get("baselines"):  # the best instruction-blind chunk per family (aqf.eval.probe_baselines)
            entry["probe_blind_baselines"] = {
                f: {"baseline": b["best_blind"], "correctness": b["rates"][b["best_blind"]]["value"]}
                for f, b in pr["baselines"].items()
            }
            # the frame-blind line at the side word (object located): what the words alone meet
            words = {
                f: b["rates"]["side_word_line"]["value"]
                for f, b in pr["baselines"].items()
                if "side_word_line" in b["rates"]
            }
            if words:
                entry["probe_words_only_baselines"] = words
    return entry


def policy_numbers(study: Study, state: dict | None = None) -> dict:
    """``{"seed": first seed, KEY: entry, ..., "other_seeds": {seed: {KEY: entry}}, "command"}``
    (``state``: the study's ``stages.json`` content, read here when not given)."""
    state = read_state(study.root) if state is None else state
    out: dict = {"seed": study.seeds[0]}
    rest: dict = {}
    for seed in study.seeds:
        for spec in study.specs:
            e = policy_entry(study, seed, spec, state)
            if e is None:
                continue
            key = POLICY_KEYS.get(spec.name, spec.name)
            (out if seed == study.seeds[0] else rest.setdefault(str(seed), {}))[key] = e
    if rest:
        out["other_seeds"] = rest
    sets = "".join(f" --set {o}" for o in study.overrides)
    seeds = f" --seeds {len(study.seeds)}" if len(study.seeds) != study.cfg.reproduce.seeds else ""
    out["command"] = f"aqf reproduce --preset {study.preset}{sets}{seeds} --out {study.root}"
    return out


# the prerequisite issues' bars (16: a backbone that generates frame-grounded instructions; 17:
# policies that follow the instruction given), checked on the study's own runs
COMPETENCE_BARS = (
    ("backbone: generated direction accuracy on val, points above the majority direction", 0.25, "min"),
    ("open-loop direction agreement on val, the instruction given", 0.85, "min"),
    ("left-right cosine at Action (uncentred)", 0.6, "max"),
    ("probe: directional control", 0.8, "min"),
    ("probe: object grounding", 0.5, "min"),
)


def competence_rows(numbers: dict, state: dict) -> list[list[str]]:
    """Rows (bar, threshold, then per reference run: measured and met) of the prerequisite bars for
    the two ``action_update_blocked`` references (``numbers``: :func:`policy_numbers`; ``state``:
    the study's stages.json content, whose backbone stage holds the generation numbers)."""
    inst = (state.get("stages", {}).get("backbone", {}).get("summary") or {}).get("instruction", {}).get("val") or {}
    gain = None
    if inst.get("direction_accuracy") is not None and inst.get("majority_direction_baseline") is not None:
        gain = inst["direction_accuracy"] - inst["majority_direction_baseline"]
    rows = []
    for i, ((name, bar, kind), get) in enumerate(
        zip(
            COMPETENCE_BARS,
            (
                lambda e: gain,
                lambda e: (e.get("val") or {}).get("direction_agreement"),
                lambda e: e.get("lr_cosine_action"),
                lambda e: (e.get("probes") or {}).get("directional_control"),
                lambda e: (e.get("probes") or {}).get("object_grounding"),
            ),
        )
    ):
        threshold = f"{bar:.2f}" if kind == "max" else (f"+{100 * bar:.0f} points" if i == 0 else f"{100 * bar:.0f}%")
        row = [name, ("<= " if kind == "max" else ">= ") + threshold]
        for key in ("reference", "df_reference"):
            v = get(numbers.get(key) or {})
            if v is None:
                row += ["–", "–"]
                continue
            met = v <= bar if kind == "max" else v >= bar
            shown = f"{v:.3f}" if kind == "max" else (f"{100 * v:+.1f} points" if i == 0 else _pct(v))
            row += [shown, "met" if met else "**not met**"]
        rows.append(row)
    if inst:
        rows[0][0] += (
            f" ({100 * inst['direction_accuracy']:.1f}% against {100 * inst['majority_direction_baseline']:.1f}%;"
            " the backbone is shared)"
        )
    return rows


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}%"


def _interval(iv: dict | None) -> str:
    if not iv:
        return "–"
    base = f"{100 * iv['rate']:.1f}%"
    if iv.get("lo") is None or iv["lo"] != iv["lo"]:  # one episode: no interval
        return base
    return f"{base} [{100 * iv['lo']:.1f}, {100 * iv['hi']:.1f}]"


def _with_blind(probes: dict, blind: dict, family: str, words: dict | None = None) -> str:
    """A probe family's correctness, with the best instruction-blind baseline's in brackets (and,
    where the words alone name the target, the frame-blind line at the side word)."""
    b = blind.get(family)
    w = (words or {}).get(family)
    tail = [f"blind {_pct(b['correctness'])}"] if b else []
    tail += [f"words only {_pct(w)}"] if w is not None else []
    return _pct(probes.get(family)) + (f" ({', '.join(tail)})" if tail else "")


def policy_rows(numbers: dict) -> list[list[str]]:
    """Table rows of :func:`policy_numbers`' first seed."""
    rows = []
    for key, e in numbers.items():
        if not isinstance(e, dict) or "run" not in e:
            continue
        val, pr, blind = e.get("val", {}), e.get("probes", {}), e.get("probe_blind_baselines", {})
        cos = e.get("lr_cosine_action")
        rows.append(
            [
                f"{e['run']} (`{key}`)",
                str(e.get("steps")),
                f"{e.get('train_seconds')}",
                str(val.get("rows_with_motion", "–")),
                _interval(val.get("direction_agreement_interval")),
                _interval(val.get("majority_direction_baseline_interval")),
                "–" if cos is None else f"{cos:.3f}",
                _with_blind(pr, blind, "directional_control"),
                _with_blind(pr, blind, "object_grounding"),
                _with_blind(pr, blind, "object_located", e.get("probe_words_only_baselines")),
            ]
        )
    return rows


POLICY_HEADER = [
    "Run",
    "Steps",
    "Train s",
    "Val rows (motion)",
    "Direction agreement",
    "Always the majority direction",
    "L/R cosine at Action",
    "Probe: directional control",
    "Probe: object grounding",
    "Probe: object located by its side (diagnostic)",
]
