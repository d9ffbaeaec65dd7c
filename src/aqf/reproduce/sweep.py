"""The action-pressure sweep of a study (``reproduce.sweep``): *when* does action supervision
routed into the backbone break its generation, and does the interface matter?

The paper's claim is causal: under ``full_update`` the action loss rewrites the backbone's
instruction representations through direct fusion until its generations go out of distribution,
while the Action QFormer keeps them. The sweep measures that as a dose-response curve. From one
pretrained backbone, every cell starts from its interface's ``action_update_blocked`` run of the
study (the warm start: an interface and a head trained on the untouched backbone) and trains
``reproduce.sweep.steps`` more under ``full_update`` at one action pressure:

* the r schedule's final value (``r_end``; r weighs L_lang against L_action, so a lower end
  leaves the language side less of the loss),
* the backbone's learning-rate multiplier (``backbone_lr_scale``).

Each interface's reference cell trains the same steps from the same start under
``action_update_blocked`` (no action gradient reaches the backbone). On held-out val rows each
cell is measured open loop (:func:`measure_cell`): the greedy generated instructions' OOD rate and
direction accuracy, the policy's direction agreement with the instruction given, the backbone's
L_action and L_lang gradient norms over the phase, the drift of the instruction tokens' states
against the reference cell (at the interface's layer and at the last layer), and the left-right
separation at Action and Action Repr. (paper cosine, centred cosine, probe accuracy).
:mod:`aqf.reproduce.sweep_report` turns the cells into the table, the phase plots and the verdicts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aqf.errors import AQFError
from aqf.io import atomic_write_json
from aqf.model.routing import REFERENCE_ROUTING

PRESSURE_ROUTING = "full_update"
CELL_FILE = "cell.json"
TOKENS_FILE = "tokens.npz"


@dataclass(frozen=True)
class SweepCell:
    """One cell: an interface trained ``steps`` from its reference under ``routing`` with the r
    schedule ending at ``r_end`` and the backbone's learning rate at ``backbone_lr_scale`` x."""

    interface: str
    routing: str
    r_end: float
    backbone_lr_scale: float

    @property
    def is_reference(self) -> bool:
        return self.routing == REFERENCE_ROUTING

    @property
    def name(self) -> str:
        if self.is_reference:
            return "reference"
        return f"r{self.r_end:g}-lr{self.backbone_lr_scale:g}"


def sweep_cells(sc, interfaces: tuple[str, ...], r_reference: float) -> list[SweepCell]:
    """Every cell of the sweep (``sc``: :class:`~aqf.reproduce.configuration_reproduce.
    PressureSweepConfig`), per interface its reference first (at ``r_reference``, the preset's r
    end, and the base learning rate), then the grid by rising pressure (learning rate, then falling
    r end)."""
    out = []
    for iface in interfaces:
        out.append(SweepCell(iface, REFERENCE_ROUTING, float(r_reference), 1.0))
        for x in sorted(sc.backbone_lr_scale):
            for r in sorted(sc.r_end, reverse=True):
                out.append(SweepCell(iface, PRESSURE_ROUTING, float(r), float(x)))
    return out


def cell_overrides(cell: SweepCell, steps: int, warm_start: Path) -> list[str]:
    """The config overrides that turn the study's policy config into the cell's."""
    return [
        f"policy.interface={cell.interface}",
        f"train.policy.routing={cell.routing}",
        f"train.policy.steps={steps}",
        f"train.policy.save_steps={max(1, steps // 2)}",
        "train.policy.save_total_limit=1",
        f"train.policy.schedules.r_loss_weight.end={cell.r_end}",
        f"train.policy.backbone_lr_scale={cell.backbone_lr_scale}",
        f"train.policy.init_from={warm_start}",
        # a 200-step phase does not win back a compile's cold start (about a minute)
        "train.policy.compile=false",
        # the cell's own measures (below) replace the training's open-loop report
        "train.policy.eval_rows=16",
    ]


# --------------------------------------------------------------------------- measures
def _sample_rows(table, n: int, seed: int) -> list[int]:
    n = min(int(n), len(table))
    return sorted(np.random.default_rng(seed).choice(len(table), size=n, replace=False).tolist())


def grad_norm_summary(log_history: list[dict]) -> dict:
    """Means over the phase's logged steps of the backbone's gradient norms of L_action and L_lang
    (unweighted) and of their loss-weighted shares ((1 - r) x and r x)."""
    pts = [h for h in log_history if "grad_norm/backbone_action" in h]
    if not pts:
        return {"logged_steps": 0}

    def mean(xs):
        xs = [x for x in xs if x is not None and np.isfinite(x)]
        return float(np.mean(xs)) if xs else float("nan")

    r = [h.get("schedule/r_loss_weight") for h in pts]
    act = [h["grad_norm/backbone_action"] for h in pts]
    lang = [h.get("grad_norm/backbone_language") for h in pts]
    return {
        "logged_steps": len(pts),
        "backbone_action": mean(act),
        "backbone_language": mean(lang),
        "language_backbone_action": mean([h.get("grad_norm/language_backbone_action") for h in pts]),
        "weighted_action": mean([(1 - ri) * a for ri, a in zip(r, act) if ri is not None]),
        "weighted_language": mean([ri * g for ri, g in zip(r, lang) if ri is not None and g is not None]),
        "mean_r": mean(r),
    }


def token_drift(h: np.ndarray, ref: np.ndarray) -> dict:
    """Drift of the instruction tokens' states ``h`` (N, D) against the reference cell's ``ref``:
    the mean drift energy (mean squared difference per dimension), cosine similarity and L2."""
    from aqf.analysis import measures as M

    if h.shape != ref.shape:
        raise AQFError("a sweep cell tokenised the reference's rows differently; are they the same backbone?")
    return {
        "tokens": int(len(h)),
        "drift_energy_mean": float(M.drift_energy(h, ref).mean()),
        "cosine_mean": float((1.0 - M.cosine_distance(h, ref)).mean()),
        "l2_mean": float(M.l2_distance(h, ref).mean()),
    }


def measure_cell(
    policy: str | Path,
    val,
    train,
    eval_rows: int,
    seed: int,
    analysis,
    reference_tokens: dict[str, np.ndarray] | None = None,
) -> tuple[dict, dict[str, np.ndarray]]:
    """The open-loop measures of one trained cell (see the module docstring) on held-out ``val``
    rows: ``eval_rows`` rows drawn by ``seed`` for generation and given-instruction direction, the
    analysis' explicit left / right and "move forward" rows for separation and drift.
    ``reference_tokens``: the reference cell's instruction-token states (None for the reference
    itself). Returns the measures and this cell's token states (for the cells after it)."""
    from aqf.analysis.analyze import distinction, select_rows
    from aqf.analysis.extract import extract
    from aqf.eval.metrics import wilson_interval
    from aqf.eval.open_loop import evaluate_open_loop, majority_direction, mean_chunk
    from aqf.model.modeling_vla import hidden_state_index, load_policy
    from aqf.model.sequence import SequenceBuilder
    from aqf.train.pretrain_backbone import instruction_competence

    model = load_policy(policy).model
    builder = SequenceBuilder(model.processor, model.backbone_cfg)
    idx = _sample_rows(val, eval_rows, seed)
    rows = [val[i] for i in idx]
    gen = instruction_competence(model.backbone, model.processor.tokenizer, builder, rows)
    n = gen["rows"]
    k_dir, k_ood = round(gen["direction_accuracy"] * n), round(gen["ood_rate"] * n)
    ol = evaluate_open_loop(model, builder, val, eval_rows, seed, mean_chunk(train), majority=majority_direction(train))
    n_ol = int(ol.get("rows_with_motion") or 0)
    k_ol = round(float(ol["direction_agreement"]) * n_ol) if n_ol else 0
    try:
        d_rows, _, n_rows = select_rows(val, analysis)
    except AQFError as exc:  # a split without explicit left and right rows: no separation, no drift
        d_rows, n_rows, why = [], [], str(exc)
    sep, tokens, drift, labels = None, {}, {}, [r["label"] for r in d_rows]
    if d_rows:
        neutral = slice(len(d_rows), len(d_rows) + len(n_rows))
        f = extract(model, d_rows + n_rows, False, analysis.num_samples, analysis.batch_size, seed)
        sep = distinction(f, labels, neutral, seed)
        n_layers = int(model.backbone.config.text_config.num_hidden_layers)
        layers = {"interface_layer": hidden_state_index(model.backbone_cfg.hidden_layer, n_layers)}
        tokens = {"interface_layer": np.concatenate(f.tokens[: len(d_rows)])}
        if n_layers != layers["interface_layer"]:
            layers["last_layer"] = n_layers
            fl = extract(model, d_rows, False, 1, analysis.batch_size, seed, token_layer=n_layers)
            tokens["last_layer"] = np.concatenate(fl.tokens)
        if reference_tokens is not None:
            drift = {
                k: {"layer": layers[k], **token_drift(v, reference_tokens[k])}
                for k, v in tokens.items()
                if k in reference_tokens
            }
    out = {
        "generation": {
            "rows": n,
            "ood_rate": gen["ood_rate"],
            "ood_interval": list(wilson_interval(k_ood, n)),
            "direction_accuracy": gen["direction_accuracy"],
            "direction_interval": list(wilson_interval(k_dir, n)),
            "majority_direction_baseline": gen["majority_direction_baseline"],
            "majority_direction": gen["majority_direction"],
            "top_generated": dict(list(gen["top_generated"].items())[:3]),
        },
        "given_instruction": {
            "rows_with_motion": n_ol,
            "direction_agreement": float(ol["direction_agreement"]),
            "direction_interval": list(wilson_interval(k_ol, n_ol)) if n_ol else [float("nan")] * 2,
            "majority_direction_baseline": ol.get("majority_direction_baseline_agreement"),
            "ade_m": ol.get("ade_m"),
        },
        "separation": {lv: sep[lv] for lv in ("action", "action_repr")} if sep else None,
        "separation_rows": {"left": labels.count("left"), "right": labels.count("right"), "neutral": len(n_rows)},
        "drift": drift,
    }
    if sep is None:
        out["separation_missing"] = why
    return out, tokens


def save_tokens(path: Path, tokens: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **tokens)
    tmp.replace(path)


def load_tokens(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise AQFError(f"the sweep's reference cell has no {path.name} under {path.parent}; run its stage first")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def run_cell(study, seed: int, cell: SweepCell) -> dict:
    """Trains one cell (resuming inside like every policy run) and measures it; writes
    ``cell.json`` (and, for the reference, its token states) atomically; returns the cell's record."""
    from aqf.config import load_config
    from aqf.data.provenance import load_labeled_dataset
    from aqf.train.train_policy import train_policy

    sc = study.cfg.reproduce.sweep
    ref_spec = study.reference_spec(cell.interface)
    warm = study.train_dir(seed, ref_spec) / "policy"
    if not (warm / "aqf_policy.json").is_file():
        raise AQFError(f"the sweep starts from {warm}, which holds no policy; train the study's references first")
    out = study.sweep_dir(seed) / cell.interface / cell.name
    # the study's settings for this interface's runs, then the cell's (the later override wins)
    cfg = load_config(study.preset, study.policy_overrides(seed, ref_spec) + cell_overrides(cell, sc.steps, warm))
    m = train_policy(study.data("train"), out / "run", cfg, val=study.data("val"))
    val, _ = load_labeled_dataset(study.data("val"), cfg.data)
    train, _ = load_labeled_dataset(study.data("train"), cfg.data)
    ref_tokens = (
        None if cell.is_reference else load_tokens(study.sweep_dir(seed) / cell.interface / "reference" / TOKENS_FILE)
    )
    measures, tokens = measure_cell(
        out / "run" / "policy", val, train, sc.eval_rows, seed, study.cfg.analysis, ref_tokens
    )
    if cell.is_reference:
        save_tokens(out / TOKENS_FILE, tokens)
    record = {
        "interface": cell.interface,
        "cell": cell.name,
        "routing": cell.routing,
        "r_end": cell.r_end,
        "backbone_lr_scale": cell.backbone_lr_scale,
        "steps": sc.steps,
        "warm_start": str(warm),
        "train_seconds": m.get("train_seconds"),
        "grad_norm": grad_norm_summary(m.get("log_history", [])),
        **measures,
    }
    atomic_write_json(out / CELL_FILE, record)
    return record


def read_cells(sweep_dir: Path) -> list[dict]:
    """Every measured cell under a seed's sweep folder (interface / cell / cell.json)."""
    cells = []
    for f in sorted(Path(sweep_dir).glob(f"*/*/{CELL_FILE}")):
        try:
            cells.append(json.loads(f.read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            raise AQFError(f"sweep cell '{f}' is unreadable ({exc}); rerun its stage") from None
    return cells


__all__ = [
    "SweepCell",
    "cell_overrides",
    "grad_norm_summary",
    "measure_cell",
    "read_cells",
    "run_cell",
    "sweep_cells",
    "token_drift",
]
