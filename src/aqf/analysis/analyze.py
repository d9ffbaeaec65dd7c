"""``aqf analyze``: the mechanistic analysis of a set of training runs (paper §5, Supplement C).

Input: training run folders (``aqf train policy --out``; a bare policy folder works too) of one or
both interfaces under several gradient-routing settings, and a data split. Each interface family
needs its ``action_update_blocked`` run: every other setting is compared with that architecture-
matched reference on the same inputs.

* **directional distinction**: rows with an explicit left / right motion instruction; Fisher score,
  class-mean cosine (the paper's), the class-mean cosine centred on "move forward" rows and a
  cross-validated linear-probe accuracy at Action (the medoid trajectory), Action Repr (z), Instr
  Repr and Img Repr; per run, and over training from the run's saved checkpoints;
* **gradient norms**: the backbone's L_action gradient norm over steps, from the training log;
* **token rewriting** of the instruction-span hidden states against the reference;
* **attention stability** of the target-noun tokens' attention over the image tokens (object-template
  rows), per layer and head, against the reference.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from aqf.analysis import measures as M
from aqf.analysis.configuration_analysis import AnalysisConfig
from aqf.analysis.extract import TOKEN_GROUPS, Features, extract, phrase_span
from aqf.errors import AQFError
from aqf.eval.open_loop import separation_class
from aqf.io import atomic_write_json, ensure_writable_dir

REFERENCE = "action_update_blocked"
LEVELS = ("action", "action_repr", "instr_repr", "img_repr")
LEVEL_TITLES = {
    "action": "Action",
    "action_repr": "Action Repr.",
    "instr_repr": "Instr. Repr.",
    "img_repr": "Img. Repr.",
}


# --------------------------------------------------------------------------- inputs
def policy_dir(run: str | Path) -> Path:
    p = Path(run)
    return p / "policy" if (p / "policy" / "aqf_policy.json").is_file() else p


def run_info(run: str | Path) -> dict:
    """Interface, routing and architecture of a run (errors name what is wrong)."""
    from aqf.model.checkpoint import read_policy_meta

    pol = policy_dir(run)
    meta = read_policy_meta(pol)
    cfg = meta["model"]
    bb = (
        json.loads((pol / "backbone" / "config.json").read_text())
        if (pol / "backbone" / "config.json").is_file()
        else {}
    )
    text = bb.get("text_config", bb)
    arch = {
        "interface": meta["interface"],
        "interface_config": cfg["policy"].get(meta["interface"])
        or cfg["policy"].get("registered", {}).get(meta["interface"], {}),
        "head": {
            k: v for k, v in cfg["policy"]["head"].items() if k not in ("inference_steps", "num_samples", "sampler")
        },
        "hidden_size": text.get("hidden_size"),
        "layers": text.get("num_hidden_layers"),
    }
    return {
        "run": Path(run),
        "policy": pol,
        "interface": meta["interface"],
        "routing": meta["routing"],
        "step": meta.get("step"),
        "arch": arch,
    }


def check_pair(a: dict, b: dict) -> None:
    if a["arch"] != b["arch"]:
        diff = sorted(k for k in a["arch"] if a["arch"][k] != b["arch"].get(k))
        raise AQFError(
            f"'{a['run']}' and '{b['run']}' have different architectures ({', '.join(diff)} differ); "
            "rewriting and attention are only compared between architecture-matched runs"
        )


def group_runs(runs: list[str | Path]) -> dict[str, dict[str, dict]]:
    """interface -> routing -> run info; each interface must hold its reference run."""
    if not runs:
        raise AQFError("aqf analyze needs at least one run folder (--run)")
    groups: dict[str, dict[str, dict]] = {}
    for r in runs:
        info = run_info(r)
        g = groups.setdefault(info["interface"], {})
        if info["routing"] in g:
            raise AQFError(
                f"two {info['interface']} runs with routing {info['routing']}: '{g[info['routing']]['run']}' and '{r}'"
            )
        g[info["routing"]] = info
    for iface, g in groups.items():
        if REFERENCE not in g:
            raise AQFError(
                f"no {REFERENCE} reference run for {iface} (got {', '.join(g)}); train one with "
                f"`aqf train policy --interface {iface} --routing {REFERENCE}`"
            )
        for info in g.values():
            check_pair(g[REFERENCE], info)
    return groups


def select_rows(table, ac: AnalysisConfig) -> tuple[list[dict], list[dict], list[dict]]:
    """(directional rows: explicit left / right motion instructions, balanced and capped;
    attention rows: object templates whose target noun is in the text; neutral rows: "move
    forward" instructions, capped like a class, the centre of the centred cosine)."""
    left, right, att, neutral = [], [], [], []
    for i in range(len(table)):
        tmpl, cls = table[i]["template"], separation_class(table[i])
        if cls == "neutral" and len(neutral) < ac.max_per_class:
            neutral.append(i)
        if cls in ("left", "right"):
            (left if cls == "left" else right).append(i)
        elif tmpl in ("move_towards", "go_around") and len(att) < ac.attention_rows:
            if phrase_span(table[i]["instruction"].split(), table[i]["instruction"]):
                att.append(i)
    if not left or not right:
        raise AQFError(
            f"the analysis data has {len(left)} explicit-left and {len(right)} explicit-right rows; "
            "both are needed for the directional distinction (use a larger or another split)"
        )
    n = min(ac.max_per_class, len(left), len(right))
    pick = left[:n] + right[:n]
    rows = [dict(table[i], label="left" if k < n else "right") for k, i in enumerate(pick)]
    return rows, [dict(table[i], label="object") for i in att], [dict(table[i], label="neutral") for i in neutral]


# --------------------------------------------------------------------------- measures
def distinction(f: Features, labels: list[str], neutral: slice | None = None, seed: int = 0) -> dict:
    """:func:`~aqf.analysis.measures.left_right_separation` at every level; ``labels`` name the
    first rows of ``f`` (left / right), ``neutral`` the slice of ``f``'s rows that are neutral
    ("move forward")."""
    lab = np.asarray(labels)
    out = {}
    for lv in LEVELS:
        x = getattr(f, lv)
        d = x[: len(lab)]
        ref = x[neutral] if neutral is not None else x[:0]
        out[lv] = M.left_right_separation(d[lab == "left"], d[lab == "right"], ref, seed)
    return out


def rewriting(f: Features, ref: Features, n_rows: int, tau: float) -> dict:
    """Token rewriting of the first ``n_rows`` rows' instruction tokens against the reference."""
    h = np.concatenate(f.tokens[:n_rows])
    r = np.concatenate(ref.tokens[:n_rows])
    if h.shape != r.shape:
        raise AQFError("the compared runs tokenised the same inputs differently; are they the same backbone?")
    groups = sum(ref.groups[:n_rows], [])
    words = [w.strip().lower() for w in sum(ref.words[:n_rows], [])]
    energy = M.drift_energy(h, r)
    cos_sim = 1.0 - M.cosine_distance(h, r)
    l2 = M.l2_distance(h, r)
    adf = M.active_dim_fraction(h, r, tau)
    sub = M.subspace_stats(h - r)
    cd = 1.0 - cos_sim
    per_word: dict[str, list[float]] = {}
    for w, g, c in zip(words, groups, cd):
        if g in ("control", "spatial"):
            per_word.setdefault(w, []).append(float(c))
    return {
        "tokens": int(len(h)),
        "cosine_mean": float(cos_sim.mean()),
        "cosine_std": float(cos_sim.std()),
        "l2_mean": float(l2.mean()),
        "l2_std": float(l2.std()),
        "drift_energy_mean": float(energy.mean()),
        "active_dim_fraction_mean": float(adf.mean()),
        "subspace": sub,
        "group_shares": M.group_shares(energy, groups, TOKEN_GROUPS),
        "word_cosine_distance": {w: float(np.mean(v)) for w, v in sorted(per_word.items())},
        "curves": {
            "drift_energy": np.sort(energy).tolist(),
            "active_dim_fraction": np.sort(adf)[::-1].tolist(),
            "dim_active_token_fraction": np.sort(M.dim_active_token_fraction(h, r, tau))[::-1].tolist(),
            "energy_vs_adf": [energy.tolist(), adf.tolist()],
        },
    }


def attention_compare(f: Features, ref: Features, offset: int, end: int, top_fraction: float) -> dict:
    """Per attention row (rows ``offset:end``; head- and layer-averaged) and per layer x head
    stability against the reference."""
    rows, per_head = [], []
    for b in range(offset, end):
        a, r = f.attention[b], ref.attention[b]
        if a is None or r is None:
            continue
        grid = ref.grid[b]
        rows.append(M.attention_stability(a.mean((0, 1)), r.mean((0, 1)), grid, top_fraction))
        per_head.append(
            [
                [
                    M.attention_stability(a[i, j], r[i, j], grid, top_fraction)["reference_region_mass"]
                    for j in range(a.shape[1])
                ]
                for i in range(a.shape[0])
            ]
        )
    if not rows:
        return {"rows": 0}
    keys = rows[0].keys()
    return {
        "rows": len(rows),
        "mean": {k: float(np.nanmean([x[k] for x in rows])) for k in keys},
        "per_row": rows,
        "per_head_reference_mass": np.mean(per_head, axis=0).tolist(),
    }


def grad_norm_curve(run: Path) -> list[tuple[int, float]]:
    """(step, backbone L_action gradient norm) from the run's training log."""
    for f in [run / "metrics.json"] + sorted(
        run.glob("checkpoints/checkpoint-*/trainer_state.json"), key=lambda p: -int(p.parent.name.split("-")[1])
    ):
        if f.is_file():
            hist = json.loads(f.read_text()).get("log_history", [])
            pts = [
                (int(h["step"]), float(h["grad_norm/backbone_action"]))
                for h in hist
                if "grad_norm/backbone_action" in h
            ]
            if pts:
                return pts
    return []


def checkpoints_of(run: Path) -> list[tuple[int, Path]]:
    out = []
    for c in (run / "checkpoints").glob("checkpoint-*") if (run / "checkpoints").is_dir() else []:
        if (c / "aqf_policy.json").is_file():
            out.append((int(c.name.split("-")[1]), c))
    return sorted(out)


# --------------------------------------------------------------------------- the command
def analyze(
    runs: list[str | Path],
    data: str | Path,
    out: str | Path,
    settings: AnalysisConfig | None = None,
    seed: int = 0,
    over_training: bool = True,
    show_progress: bool = True,
) -> dict:
    """The mechanism analyses of ``runs`` on the rows of ``data`` (``settings``: ``analysis.*``;
    ``seed`` seeds the sampling noise), written to ``out``."""
    from tqdm import tqdm

    from aqf.data.store import load_dataset_dir
    from aqf.model.modeling_vla import load_policy

    ac = settings or AnalysisConfig()
    groups = group_runs(runs)
    table, _ = load_dataset_dir(data)
    d_rows, a_rows, n_rows = select_rows(table, ac)
    # neutral rows last: the attention analysis reads the rows after the directional ones
    rows = d_rows + a_rows + n_rows
    neutral = slice(len(d_rows) + len(a_rows), len(rows))
    labels = [r["label"] for r in d_rows]
    out = ensure_writable_dir(out)
    jobs = [(iface, routing, info) for iface, g in groups.items() for routing, info in g.items()]
    ckpts = {(i, r): (checkpoints_of(info["run"]) if over_training else []) for i, r, info in jobs}
    bar = tqdm(
        total=len(jobs) + sum(len(v) for v in ckpts.values()),
        unit="model",
        desc="analyze",
        disable=not show_progress,
        dynamic_ncols=True,
    )
    feats: dict[tuple[str, str], Features] = {}
    res: dict = {
        "data": str(Path(data).resolve()),
        "rows": {
            "left": labels.count("left"),
            "right": labels.count("right"),
            "attention": len(a_rows),
            "neutral": len(n_rows),
        },
        "config": asdict(ac),
        "runs": {},
        "distinction": {},
        "over_training": {},
        "grad_norm": {},
        "rewriting": {},
        "attention": {},
    }
    try:
        for iface, routing, info in jobs:
            lp = load_policy(info["policy"])
            f = extract(lp.model, rows, True, ac.num_samples, ac.batch_size, seed)
            feats[(iface, routing)] = f
            key = f"{iface}/{routing}"
            res["runs"][key] = {
                "run": str(info["run"]),
                "step": info["step"],
                "eager_max_abs_diff": f.eager_max_abs_diff,
            }
            res["distinction"][key] = distinction(f, labels, neutral, seed)
            res["grad_norm"][key] = grad_norm_curve(info["run"])
            bar.update(1)
            series = []
            for step, c in ckpts[(iface, routing)]:
                lc = load_policy(c)
                series.append(
                    {
                        "step": step,
                        **distinction(
                            extract(lc.model, d_rows + n_rows, False, ac.num_samples, ac.batch_size, seed),
                            labels,
                            slice(len(d_rows), len(d_rows) + len(n_rows)),
                            seed,
                        ),
                    }
                )
                bar.update(1)
            res["over_training"][key] = series
        for iface, g in groups.items():
            ref = feats[(iface, REFERENCE)]
            for routing in g:
                if routing == REFERENCE:
                    continue
                key = f"{iface}/{routing}"
                f = feats[(iface, routing)]
                res["rewriting"][key] = rewriting(f, ref, len(d_rows), ac.active_threshold)
                res["attention"][key] = attention_compare(
                    f, ref, len(d_rows), len(d_rows) + len(a_rows), ac.top_fraction
                )
        if any(r == "full_update" for _, r in feats):
            from aqf.analysis.estimates import claim_estimates

            # intervals over the held-out rows for the measures the study's claims read
            res["estimates"] = claim_estimates(feats, labels, "full_update", REFERENCE, seed=seed)
    finally:
        bar.close()
    from aqf.analysis.report import write_outputs

    write_outputs(res, out, feats, rows, len(d_rows))
    atomic_write_json(out / "analysis.json", res)
    return res


def load_analysis(out: str | Path) -> dict:
    f = Path(out) / "analysis.json"
    if not f.is_file():
        raise AQFError(f"'{out}' holds no analysis.json (run `aqf analyze` first)")
    return json.loads(f.read_text())
