"""The action-pressure sweep's table, phase plots and verdicts (:mod:`aqf.reproduce.sweep`).

The verdict rule was fixed before any sweep ran (2026-12-24): a cell's generation **breaks** when
its greedy instructions are out of distribution in at least half of the rows *and* the OOD rate's
Wilson 95% interval lies above the reference cell's, or when the direction accuracy's interval
lies wholly below the majority-direction baseline of the same rows while the reference cell's does
not. It is **degraded** when the direction accuracy's interval lies wholly below the reference
cell's (a loss of grounding without a loss of format). A reference whose own generations fail the
first two tests leaves nothing to break; its interface gets no verdict.
"""

from __future__ import annotations

import math
from pathlib import Path

from aqf.eval.tables import markdown_table
from aqf.io import atomic_write_json, atomic_write_text
from aqf.reproduce.sweep import read_cells

SWEEP_FILE = "sweep.json"
FIGURES = ("sweep_generation.png", "sweep_mechanism.png")
TITLES = {"direct_fusion": "Direct Fusion", "action_qformer": "Action QFormer"}
COLOURS = {"direct_fusion": "tab:red", "action_qformer": "tab:blue"}


def _title(iface: str) -> str:
    return TITLES.get(iface, iface)


def _blind(g: dict) -> bool:
    return g["direction_interval"][1] < g["majority_direction_baseline"]


def reference_failed(reference: dict) -> bool:
    """The reference cell's own generations are mostly OOD or under the majority baseline."""
    g = reference["generation"]
    return bool(g["ood_rate"] >= 0.5 or _blind(g))


def breaks(cell: dict, reference: dict) -> bool:
    """The module docstring's rule: the cell's generation is broken."""
    g, r = cell["generation"], reference["generation"]
    ood = g["ood_rate"] >= 0.5 and g["ood_interval"][0] > r["ood_interval"][1]
    return bool(ood or (_blind(g) and not _blind(r)))


def degraded(cell: dict, reference: dict) -> bool:
    return bool(cell["generation"]["direction_interval"][1] < reference["generation"]["direction_interval"][0])


def verdicts(cells: list[dict]) -> dict[str, dict]:
    """Per interface: the broken and degraded cells (in the order of rising pressure) and a plain
    sentence saying at which pressure, if any, its generation breaks."""
    out = {}
    for iface in dict.fromkeys(c["interface"] for c in cells):
        mine = [c for c in cells if c["interface"] == iface]
        ref = next((c for c in mine if c["cell"] == "reference"), None)
        if ref is None:
            out[iface] = {"statement": f"{_title(iface)}: no reference cell, no verdict"}
            continue
        grid = [c for c in mine if c["cell"] != "reference"]
        grid.sort(key=lambda c: (c["backbone_lr_scale"], -c["r_end"]))
        if reference_failed(ref):
            g = ref["generation"]
            out[iface] = {
                "broken_cells": [],
                "degraded_cells": [],
                "reference_failed": True,
                "statement": (
                    f"{_title(iface)}: no verdict - its reference's own generations already fail (OOD "
                    f"{g['ood_rate']:.1%}, direction {g['direction_accuracy']:.1%} against a majority "
                    f"baseline of {g['majority_direction_baseline']:.1%})."
                ),
            }
            continue
        broken = [c["cell"] for c in grid if breaks(c, ref)]
        worse = [c["cell"] for c in grid if degraded(c, ref) and c["cell"] not in broken]
        if broken:
            first = next(c for c in grid if c["cell"] in broken)
            text = (
                f"{_title(iface)}: generation breaks in {len(broken)} of {len(grid)} cells, first at r end "
                f"{first['r_end']:g} with the backbone at x{first['backbone_lr_scale']:g} "
                f"(OOD {first['generation']['ood_rate']:.1%}, "
                f"direction {first['generation']['direction_accuracy']:.1%})"
            )
        else:
            text = f"{_title(iface)}: generation does not break in any of the {len(grid)} cells"
        if worse:
            text += f"; direction accuracy below the reference's interval in {', '.join(worse)}"
        out[iface] = {"broken_cells": broken, "degraded_cells": worse, "statement": text + "."}
    return out


def _pct(x, lo=None, hi=None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    s = f"{100 * x:.1f}%"
    return s + (f" [{100 * lo:.1f}, {100 * hi:.1f}]" if lo is not None else "")


def _num(x, fmt: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return format(x, fmt)


HEADER = [
    "interface",
    "cell",
    "OOD (generated)",
    "direction (generated)",
    "direction (given)",
    "backbone grad norm, L_action",
    "backbone grad norm, L_lang",
    "drift energy, interface layer",
    "drift energy, last layer",
    "cosine, Action Repr.",
    "centred cosine, Action Repr.",
    "probe, Action Repr.",
]


def table_rows(cells: list[dict]) -> list[list[str]]:
    rows = []
    for c in cells:
        g, o = c["generation"], c["given_instruction"]
        s = (c.get("separation") or {}).get("action_repr") or {}
        d = c.get("drift", {})
        rows.append(
            [
                _title(c["interface"]),
                c["cell"] if c["cell"] == "reference" else f"r end {c['r_end']:g}, lr x{c['backbone_lr_scale']:g}",
                _pct(g["ood_rate"], *g["ood_interval"]),
                _pct(g["direction_accuracy"], *g["direction_interval"]),
                _pct(o["direction_agreement"], *o["direction_interval"]),
                _num(c["grad_norm"].get("backbone_action")),
                _num(c["grad_norm"].get("backbone_language")),
                *(
                    ["0 (reference)"] * 2
                    if c["cell"] == "reference"
                    else [_num(d.get(k, {}).get("drift_energy_mean"), ".2e") for k in ("interface_layer", "last_layer")]
                ),
                _num(s.get("cosine")),
                _num(s.get("centred_cosine")),
                _pct(s.get("probe_accuracy")),
            ]
        )
    return rows


def _order(cells: list[dict]) -> list[dict]:
    return sorted(
        cells,
        key=lambda c: (
            c["interface"] != "direct_fusion",
            c["cell"] != "reference",
            c["backbone_lr_scale"],
            -c["r_end"],
        ),
    )


def phase_plots(cells: list[dict], fig_dir: Path) -> list[Path]:
    """Two PNGs: generation (OOD rate, direction accuracy; one column per backbone learning-rate
    multiplier, x: the r schedule's end, pressure rising to the right, one line per interface with
    Wilson intervals, its reference dashed) and the mechanism (backbone gradient norm of L_action,
    drift energy at the last layer, Action Repr. cosine and probe accuracy against the same x)."""
    from aqf.plotting import pyplot, save_figure

    plt = pyplot()
    grid = [c for c in cells if c["cell"] != "reference"]
    if not grid:
        return []
    scales = sorted({c["backbone_lr_scale"] for c in grid})
    r_ends = sorted({c["r_end"] for c in grid}, reverse=True)
    ifaces = list(dict.fromkeys(c["interface"] for c in cells))
    refs = {c["interface"]: c for c in cells if c["cell"] == "reference"}
    xs = list(range(len(r_ends)))

    def series(iface, x, get):
        pts = {c["r_end"]: c for c in grid if c["interface"] == iface and c["backbone_lr_scale"] == x}
        return [get(pts[r]) if r in pts else None for r in r_ends]

    out = []
    fig, axes = plt.subplots(2, len(scales), figsize=(4.2 * len(scales), 6.4), squeeze=False, sharey="row")
    for j, x in enumerate(scales):
        for i, (key, label) in enumerate((("ood", "OOD rate"), ("direction", "direction accuracy"))):
            ax = axes[i][j]
            for n_if, iface in enumerate(ifaces):
                col = COLOURS.get(iface)
                dodge = (n_if - (len(ifaces) - 1) / 2) * 0.08  # side by side where the values coincide
                vals = series(
                    iface, x, lambda c: c["generation"][f"{key}_rate" if key == "ood" else "direction_accuracy"]
                )
                ivs = series(iface, x, lambda c: c["generation"][f"{key}_interval"])
                pts = [(k, v, iv) for k, v, iv in zip(xs, vals, ivs) if v is not None]
                if pts:
                    ax.errorbar(
                        [p[0] + dodge for p in pts],
                        [p[1] for p in pts],
                        yerr=[[p[1] - p[2][0] for p in pts], [p[2][1] - p[1] for p in pts]],
                        marker="o",
                        capsize=3,
                        color=col,
                        label=_title(iface),
                    )
                if iface in refs:
                    rv = refs[iface]["generation"]["ood_rate" if key == "ood" else "direction_accuracy"]
                    ax.axhline(rv, color=col, ls="--", lw=1, label=f"{_title(iface)} reference")
            if key == "direction" and grid:
                ax.axhline(grid[0]["generation"]["majority_direction_baseline"], color="grey", ls=":", label="majority")
            ax.set_xticks(xs, [f"{r:g}" for r in r_ends])
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"backbone lr x{x:g}: {label}", fontsize=9)
            if i == 1:
                ax.set_xlabel("r schedule end (pressure rises to the right)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    out.append(save_figure(fig, fig_dir / FIGURES[0]))

    metrics = (
        ("backbone |grad L_action|", lambda c: c["grad_norm"].get("backbone_action")),
        ("drift energy, last layer", lambda c: c.get("drift", {}).get("last_layer", {}).get("drift_energy_mean")),
        ("cosine, Action Repr.", lambda c: ((c.get("separation") or {}).get("action_repr") or {}).get("cosine")),
        (
            "probe accuracy, Action Repr.",
            lambda c: ((c.get("separation") or {}).get("action_repr") or {}).get("probe_accuracy"),
        ),
    )
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.0 * len(metrics), 3.4), squeeze=False)
    labels = [f"x{x:g}\nr {r:g}" for x in scales for r in r_ends]
    for ax, (name, get) in zip(axes[0], metrics):
        for iface in ifaces:
            vals = [v for x in scales for v in series(iface, x, get)]
            ax.plot(
                range(len(vals)),
                [float("nan") if v is None else v for v in vals],
                "o-",
                color=COLOURS.get(iface),
                label=_title(iface),
            )
            if iface in refs and get(refs[iface]) is not None:
                ax.axhline(get(refs[iface]), color=COLOURS.get(iface), ls="--", lw=1)
        ax.set_xticks(range(len(labels)), labels, fontsize=7)
        ax.set_title(name, fontsize=9)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    out.append(save_figure(fig, fig_dir / FIGURES[1]))
    return out


def write_sweep(sweep_dir: Path, meta: dict | None = None) -> dict:
    """Reads every cell under ``sweep_dir``, writes ``sweep.json`` (cells, verdicts, ``meta``),
    ``sweep.md`` and the phase plots; returns the JSON's content."""
    sweep_dir = Path(sweep_dir)
    cells = _order(read_cells(sweep_dir))
    res = {
        **(meta or {}),
        "rule": __doc__.split("\n\n")[1].replace("\n", " "),
        "verdicts": verdicts(cells),
        "cells": cells,
    }
    figs = phase_plots(cells, sweep_dir / "figures")
    md = [
        "# Action-pressure sweep",
        "",
        markdown_table(HEADER, table_rows(cells)),
        "",
        *(v["statement"] for v in res["verdicts"].values()),
        "",
        f"Rule: {res['rule']}",
        "",
        *(f"![{f.stem}](figures/{f.name})" for f in figs),
        "",
    ]
    atomic_write_text(sweep_dir / "sweep.md", "\n".join(md))
    atomic_write_json(sweep_dir / SWEEP_FILE, res)
    return res


def sweep_section(doc, study) -> None:
    """Section 8 of the study report: each seed's sweep table, verdicts and phase plots."""
    from aqf.reproduce.report_format import SECTIONS, json_or_none

    doc.add(f"## 8. {SECTIONS[7]}", "")
    sc = study.cfg.reproduce.sweep
    if not sc.enabled:
        doc.add("The sweep is off in this study (`reproduce.sweep.enabled: false`).", "")
        return
    found = False
    for seed in study.seeds:
        res = json_or_none(study.sweep_dir(seed) / SWEEP_FILE)
        if not res:
            continue
        found = True
        doc.add(
            f"Seed {seed}. Every cell starts from its interface's `action_update_blocked` run and trains "
            f"{res['steps']} steps under `full_update` with the r schedule ending at the cell's value and the "
            f"backbone's learning rate at the cell's multiple; the reference cell trains the same steps under "
            f"`action_update_blocked`. Measured open loop on {res['eval_rows']} held-out val rows (generation "
            "greedy, direction with the instruction given) and on the val split's explicit left / right rows "
            "(separation; drift of the instruction tokens' states against the reference cell). Intervals: "
            "Wilson 95% over rows, which counts the rows of one episode as independent: narrower than an "
            "interval over episodes would be.",
            "",
            markdown_table(HEADER, table_rows(res["cells"])),
            "",
            *(f"- {v['statement']}" for v in res["verdicts"].values()),
            "",
            f"Rule (fixed before the sweep ran): {res['rule']}",
            "",
        )
        figs = study.sweep_dir(seed) / "figures"
        doc.figure(figs / FIGURES[0], "Generation against action pressure (dashed: each interface's reference cell).")
        doc.figure(figs / FIGURES[1], "Gradient norm, drift and left-right separation against action pressure.")
    if not found:
        doc.add("No sweep results yet (the sweep's stages have not run).", "")


__all__ = ["breaks", "degraded", "phase_plots", "sweep_section", "table_rows", "verdicts", "write_sweep"]
