"""Tables (Markdown / CSV) and PNG plots of an analysis, in the layout of the paper's tables."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from aqf.analysis.extract import TOKEN_GROUPS
from aqf.eval.tables import markdown_table
from aqf.io import atomic_write_text
from aqf.plotting import pyplot

ROUTING_TITLES = {
    "action_update_blocked": "Action update blocked",
    "vision_encoder_frozen": "Vision encoder frozen",
    "lang_backbone_blocked": "Lang. backbone blocked",
    "full_update": "Full update",
    "block_image_route": "Image route blocked",
    "block_instruction_route": "Instruction route blocked",
}
IFACE_TITLES = {"direct_fusion": "Direct fusion", "action_qformer": "Action QFormer"}  # the paper's captions


def _iface_title(name: str) -> str:
    from aqf.model.interfaces.registry import display_name

    return IFACE_TITLES.get(name) or display_name(name)


LEVELS = ("action", "action_repr", "instr_repr", "img_repr")
LEVEL_TITLES = {
    "action": "Action",
    "action_repr": "Action Repr.",
    "instr_repr": "Instr. Repr.",
    "img_repr": "Img. Repr.",
}


def _split(key: str) -> tuple[str, str]:
    i, r = key.split("/", 1)
    return _iface_title(i), ROUTING_TITLES.get(r, r)


def format_or_na(x, fmt: str) -> str:
    """``x`` formatted, or "n/a" when absent or NaN (an analysis without neutral rows, or one
    written before the measure existed)."""
    return "n/a" if x is None or x != x else format(x, fmt)


def tables(res: dict) -> dict[str, str]:
    t = {}
    rows = [
        [*_split(k)] + [f"{d[lv]['cosine']:.3f}" for lv in LEVELS] + [f"{d[lv]['fisher']:.3f}" for lv in LEVELS]
        for k, d in res["distinction"].items()
    ]
    t["distinction"] = markdown_table(
        ["Interface", "Gradient setting"]
        + [f"cos {LEVEL_TITLES[lv]} ↓" for lv in LEVELS]
        + [f"Fisher {LEVEL_TITLES[lv]} ↑" for lv in LEVELS],
        rows,
    )
    t["distinction_probe"] = markdown_table(
        ["Interface", "Gradient setting"]
        + [f"centred cos {LEVEL_TITLES[lv]} ↓" for lv in LEVELS]
        + [f"probe {LEVEL_TITLES[lv]} ↑" for lv in LEVELS],
        [
            [*_split(k)]
            + [format_or_na(d[lv].get("centred_cosine"), ".3f") for lv in LEVELS]
            + [format_or_na(d[lv].get("probe_accuracy"), ".1%") for lv in LEVELS]
            for k, d in res["distinction"].items()
        ],
    )
    rw = res["rewriting"]
    t["tokenwise"] = markdown_table(
        [
            "Interface",
            "Comparison",
            "Cosine Mean",
            "Cosine Std",
            "L2 Mean",
            "L2 Std",
            "Drift energy",
            "Active-dim fraction",
        ],
        [
            [
                *_split(k),
                f"{v['cosine_mean']:.3f}",
                f"{v['cosine_std']:.3f}",
                f"{v['l2_mean']:.3f}",
                f"{v['l2_std']:.3f}",
                f"{v['drift_energy_mean']:.4g}",
                f"{v['active_dim_fraction_mean']:.3f}",
            ]
            for k, v in rw.items()
        ],
    )
    t["subspace"] = markdown_table(
        ["Interface", "Comparison", "Mean Sq.", "Eff. Rank", "Top-5 Var.", "Top-10 Var.", "Tail@20"],
        [
            [
                *_split(k),
                f"{v['subspace']['mean_square']:.4g}",
                f"{v['subspace']['effective_rank']:.2f}",
                f"{v['subspace']['top5_share']:.3f}",
                f"{v['subspace']['top10_share']:.3f}",
                f"{v['subspace']['tail20_share']:.3f}",
            ]
            for k, v in rw.items()
        ],
    )
    t["rewrite_share"] = markdown_table(
        ["Interface", "Comparison"] + [g.capitalize() for g in TOKEN_GROUPS],
        [[*_split(k)] + [f"{v['group_shares'][g]:.3f}" for g in TOKEN_GROUPS] for k, v in rw.items()],
    )
    att = {k: v for k, v in res["attention"].items() if v.get("rows")}
    akeys = ("reference_region_mass", "centre_shift", "correlation", "topk_iou", "recall", "non_reference_mass")
    t["attention"] = markdown_table(
        [
            "Interface",
            "Comparison",
            "Rows",
            "Ref.-region mass ↑",
            "Centre shift (patches) ↓",
            "Correlation ↑",
            "Top-k IoU@10 ↑",
            "Recall@10 ↑",
            "Non-ref. mass ↓",
        ],
        [[*_split(k), str(v["rows"])] + [f"{v['mean'][m]:.3f}" for m in akeys] for k, v in att.items()],
    )
    gn = []
    for k, pts in res["grad_norm"].items():
        if pts:
            vals = [p[1] for p in pts]
            gn.append(
                [
                    *_split(k),
                    str(len(pts)),
                    f"{np.mean(vals[:10]):.4f}",
                    f"{np.mean(vals[-10:]):.4f}",
                    f"{max(vals):.4f}",
                ]
            )
    t["grad_norm"] = markdown_table(
        ["Interface", "Gradient setting", "Logged steps", "First 10 (mean)", "Last 10 (mean)", "Max"], gn
    )
    return t


def markdown(res: dict, figs: list[Path]) -> str:
    t = tables(res)
    n = res["rows"]
    parts = [
        "# Mechanistic analysis",
        "",
        f"Data: `{res['data']}` — {n['left']} explicit-left and {n['right']} explicit-right rows (directional "
        f"distinction, token rewriting), {n['attention']} object-template rows (attention). Every comparison is "
        "against the architecture-matched `action_update_blocked` run on the same inputs.",
        "",
        "## Left-right distinction (cosine of class means, lower is clearer; Fisher score, higher is clearer)",
        "",
        t["distinction"],
        "",
        f'Centred on the {n.get("neutral", 0)} "move forward" rows, the class-mean cosine is -1 when left '
        "and right move a representation in opposite directions away from straight and +1 when they move it "
        "the same way; the probe is the cross-validated accuracy of a linear (logistic) left-vs-right "
        "classifier, chance 50%.",
        "",
        t["distinction_probe"],
        "",
        "## Backbone L_action gradient norm",
        "",
        t["grad_norm"],
        "",
        "## Token rewriting (instruction span, last hidden layer)",
        "",
        t["tokenwise"],
        "",
        "### Rewriting subspace",
        "",
        t["subspace"],
        "",
        "### Rewrite share by token group",
        "",
        t["rewrite_share"],
        "",
        "## Instruction-to-visual attention stability (target-noun tokens, layer- and head-averaged)",
        "",
        t["attention"],
        "",
        "## Figures",
        "",
    ]
    parts += [f"![{p.stem}](figures/{p.name})" for p in figs]
    return "\n".join(parts) + "\n"


def csv_text(res: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["section", "interface", "routing", "metric", "value"])
    for k, d in res["distinction"].items():
        i, r = k.split("/", 1)
        for lv in LEVELS:
            for m in ("cosine", "fisher", "centred_cosine", "probe_accuracy"):
                if m in d[lv]:
                    w.writerow(["distinction", i, r, f"{lv}_{m}", d[lv][m]])
    for k, v in res["rewriting"].items():
        i, r = k.split("/", 1)
        for m in ("cosine_mean", "cosine_std", "l2_mean", "l2_std", "drift_energy_mean", "active_dim_fraction_mean"):
            w.writerow(["rewriting", i, r, m, v[m]])
        for m in ("mean_square", "effective_rank", "top5_share", "top10_share", "tail20_share"):
            w.writerow(["subspace", i, r, m, v["subspace"][m]])
        for g, s in v["group_shares"].items():
            w.writerow(["rewrite_share", i, r, g, s])
    for k, v in res["attention"].items():
        i, r = k.split("/", 1)
        for m, x in v.get("mean", {}).items():
            w.writerow(["attention", i, r, m, x])
    return buf.getvalue()


# --------------------------------------------------------------------------- plots
def _save(fig, path: Path) -> Path:
    from aqf.plotting import save_figure

    return save_figure(fig, path)


def plots(res: dict, fig_dir: Path, feats, rows, n_dir: int) -> list[Path]:
    plt = pyplot()
    out = []
    keys = list(res["distinction"])
    # Fisher / cosine / centred cosine / probe bars
    measures = (
        ("fisher", "Left-right Fisher score ↑"),
        ("cosine", "Left-right cosine of class means ↓"),
        ("centred_cosine", "Cosine centred on move-forward rows ↓"),
        ("probe_accuracy", "Cross-validated linear probe ↑ (chance 0.5)"),
    )
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.6), dpi=110)
    axes = axes.ravel()
    x = np.arange(len(LEVELS))
    wd = 0.8 / max(1, len(keys))
    for j, k in enumerate(keys):
        d = res["distinction"][k]
        for ax, (m, _) in zip(axes, measures):
            vals = [d[lv].get(m, np.nan) for lv in LEVELS]
            ax.bar(x + (j - (len(keys) - 1) / 2) * wd, vals, wd, label=" / ".join(_split(k)))
    for ax, (_, title) in zip(axes, measures):
        ax.set_xticks(x, [LEVEL_TITLES[lv] for lv in LEVELS])
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[3].axhline(0.5, color="grey", lw=0.8, ls="--")
    axes[1].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    out.append(_save(fig, fig_dir / "distinction_bars.png"))
    # gradient-norm curves and distinction over training
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.4), dpi=110)
    for k, pts in res["grad_norm"].items():
        if pts:
            axes[0].plot([p[0] for p in pts], [p[1] for p in pts], label=" / ".join(_split(k)), lw=1)
    axes[0].set_title("Backbone L_action gradient norm", fontsize=10)
    axes[0].set_xlabel("step")
    for k, series in res["over_training"].items():
        pts = sorted(
            [(s["step"], s["action_repr"]["fisher"]) for s in series]
            + [(res["runs"][k]["step"] or 0, res["distinction"][k]["action_repr"]["fisher"])]
        )
        axes[1].plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=" / ".join(_split(k)), lw=1)
    axes[1].set_title("Action Repr. Fisher score over training (saved checkpoints)", fontsize=10)
    axes[1].set_xlabel("step")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    out.append(_save(fig, fig_dir / "grad_norm_and_training.png"))
    rw = res["rewriting"]
    if rw:
        fig, axes = plt.subplots(1, 3, figsize=(14, 3.6), dpi=110)
        for k, v in rw.items():
            e, a = v["curves"]["energy_vs_adf"]
            axes[0].scatter(e, a, s=4, alpha=0.5, label=" / ".join(_split(k)))
            c = np.sort(e)
            axes[1].plot(c, np.arange(1, len(c) + 1) / len(c), label=" / ".join(_split(k)))
            sp = v["subspace"]["spectrum"][:30]
            axes[2].plot(np.arange(1, len(sp) + 1), sp, marker=".", label=" / ".join(_split(k)))
        axes[0].set(
            xscale="log",
            xlabel="drift energy (1/d)||h - h_ref||^2",
            ylabel="active-dim fraction",
            title="Per-token drift",
        )
        axes[1].set(xscale="log", xlabel="drift energy", ylabel="CDF", title="Drift energy CDF")
        axes[2].set(yscale="log", xlabel="direction", ylabel="variance share", title="Rewriting spectrum")
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
        fig.tight_layout()
        out.append(_save(fig, fig_dir / "drift_scatter_cdf_spectrum.png"))
        fig, axes = plt.subplots(1, 2, figsize=(12, 3.6), dpi=110)
        left = np.zeros(len(rw))
        names = [" / ".join(_split(k)) for k in rw]
        for g in TOKEN_GROUPS:
            vals = np.array([v["group_shares"][g] for v in rw.values()])
            axes[0].barh(names, vals, left=left, label=g)
            left += np.nan_to_num(vals)
        axes[0].set_title("Rewrite share by token group", fontsize=10)
        axes[0].legend(fontsize=7)
        for k, v in rw.items():
            c = v["curves"]["dim_active_token_fraction"]
            axes[1].plot(np.linspace(0, 1, len(c)), c, label=" / ".join(_split(k)))
        axes[1].set(
            xlabel="hidden dimensions (sorted)",
            ylabel="active-token fraction",
            title="Hidden-dimension active-token fraction",
        )
        axes[1].legend(fontsize=6)
        fig.tight_layout()
        out.append(_save(fig, fig_dir / "rewrite_share_and_dims.png"))
        words = sorted({w for v in rw.values() for w in v["word_cosine_distance"]})
        if words:
            fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(words) + 2), 0.5 * len(rw) + 1.5), dpi=110)
            mat = np.array([[v["word_cosine_distance"].get(w, np.nan) for w in words] for v in rw.values()])
            im = ax.imshow(mat, aspect="auto", cmap="magma")
            ax.set_xticks(range(len(words)), words, rotation=60, fontsize=7)
            ax.set_yticks(range(len(rw)), names, fontsize=7)
            ax.set_title("Cosine distance from the reference: control and spatial tokens", fontsize=9)
            fig.colorbar(im, ax=ax)
            fig.tight_layout()
            out.append(_save(fig, fig_dir / "control_spatial_token_rewriting.png"))
    att = {k: v for k, v in res["attention"].items() if v.get("rows")}
    if att:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), dpi=110)
        for k, v in att.items():
            m = [r["reference_region_mass"] for r in v["per_row"]]
            s = [r["centre_shift"] for r in v["per_row"]]
            axes[0].scatter(m, s, s=10, alpha=0.6, label=" / ".join(_split(k)))
            c = np.sort(m)
            axes[1].plot(c, np.arange(1, len(c) + 1) / len(c), label=" / ".join(_split(k)))
        axes[0].set(xlabel="reference-region mass", ylabel="centre shift (patches)", title="Attention stability")
        axes[1].set(xlabel="reference-region mass", ylabel="CDF", title="Reference-region mass CDF")
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
        fig.tight_layout()
        out.append(_save(fig, fig_dir / "attention_stability.png"))
        out += attention_overlays(res, fig_dir, feats, rows, n_dir)
    return out


def attention_overlays(res: dict, fig_dir: Path, feats, rows, n_dir: int, n: int = 2) -> list[Path]:
    """Frame | reference map | each compared run's map (head- and layer-averaged) for the first
    attention rows, and a layer x head grid of the first row."""
    from aqf.model.sequence import frame_array

    plt = pyplot()
    out = []
    refs = {k.split("/")[0]: k for k in res["runs"] if k.endswith("/action_update_blocked")}
    for iface, ref_key in refs.items():
        ref = feats[tuple(ref_key.split("/", 1))]
        others = [k for k in res["attention"] if k.startswith(iface + "/") and res["attention"][k].get("rows")]
        idx = [b for b in range(n_dir, len(ref.attention)) if ref.attention[b] is not None][:n]
        for b in idx:
            img = frame_array(rows[b]["image"])
            grid = ref.grid[b]
            maps = [("reference", ref.attention[b])] + [
                (k.split("/", 1)[1], feats[tuple(k.split("/", 1))].attention[b]) for k in others
            ]
            fig, axes = plt.subplots(1, len(maps) + 1, figsize=(3 * (len(maps) + 1), 3.2), dpi=100)
            axes[0].imshow(img)
            axes[0].set_title(rows[b]["instruction"][:38], fontsize=7)
            for ax, (name, a) in zip(axes[1:], maps):
                ax.imshow(img)
                ax.imshow(
                    a.mean((0, 1)).reshape(grid),
                    cmap="jet",
                    alpha=0.5,
                    extent=(0, img.shape[1], img.shape[0], 0),
                    interpolation="bilinear",
                )
                ax.set_title(ROUTING_TITLES.get(name, name), fontsize=8)
            for ax in axes:
                ax.axis("off")
            fig.tight_layout()
            out.append(_save(fig, fig_dir / f"attention_overlay_{iface}_{b - n_dir}.png"))
        if idx and others:
            b = idx[0]
            a = feats[tuple(others[-1].split("/", 1))].attention[b]
            L, H = a.shape[:2]
            fig, axes = plt.subplots(L, H, figsize=(1.6 * H, 1.6 * L), dpi=100, squeeze=False)
            for i in range(L):
                for j in range(H):
                    axes[i, j].imshow(a[i, j].reshape(ref.grid[b]), cmap="jet")
                    axes[i, j].set_title(f"L{i} H{j}", fontsize=6)
                    axes[i, j].axis("off")
            fig.suptitle(f"{_iface_title(iface)} / {others[-1].split('/', 1)[1]}: per-head attention", fontsize=8)
            fig.tight_layout()
            out.append(_save(fig, fig_dir / f"attention_heads_{iface}.png"))
    return out


def write_outputs(res: dict, out: Path, feats, rows, n_dir: int) -> None:
    figs = plots(res, out / "figures", feats, rows, n_dir)
    atomic_write_text(out / "analysis.md", markdown(res, figs))
    atomic_write_text(out / "analysis.csv", csv_text(res))
