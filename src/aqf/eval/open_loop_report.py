"""``aqf eval open-loop``: the open-loop report of a trained policy (:mod:`aqf.eval.open_loop`:
the labeled instruction teacher-forced, the medoid chunk against the expert's) on every row of a
dataset split, or a seeded subset, with Wilson intervals beside the trivial baselines.

``aqf train policy`` writes the same report on ``train.policy.eval_rows`` (64) validation rows; a
study's bars need the whole held-out split (about 1400 rows for 128 episodes), so this command
scores a finished policy folder on any split, resumably: an existing report with the same settings
is returned as it is, one with other settings is refused (nothing is overwritten)."""

from __future__ import annotations

import json
from pathlib import Path

from aqf.errors import AQFError
from aqf.io import atomic_write_json, atomic_write_text

LEVEL_NAMES = {
    "action": "Action",
    "action_repr": "Action Repr.",
    "instr_repr": "Instr. Repr.",
    "img_repr": "Img. Repr.",
}


def _interval(fraction: float | None, n: int, clusters: list | None = None) -> dict | None:
    """``fraction`` of ``n`` rows as k / n with its interval (the file keeps the key ``rate``): the
    cluster bootstrap over the rows' source episodes when ``clusters`` (``[k, n]`` per episode) is
    given, else Wilson over rows."""
    from aqf.stats import cluster_rate, wilson_rate

    if fraction is None or not n:
        return None
    if clusters:
        e = cluster_rate([c[0] for c in clusters], [c[1] for c in clusters], "episodes")
    else:
        e = wilson_rate(int(round(fraction * n)), n, "rows")
    return {
        "k": e.k,
        "n": e.n,
        "rate": e.value,
        "lo": e.lo,
        "hi": e.hi,
        "interval_method": e.method,
        "unit": e.unit,
        "units": e.units,
    }


def _training_table(lp, train_data: str | None, cfg):
    """The policy's training rows (the baselines' mean chunk and majority direction come from them)."""
    from aqf.data.provenance import load_labeled_dataset

    recorded = (lp.meta.get("provenance", {}).get("dataset") or {}).get("train")
    path = train_data or recorded
    if not path:
        raise AQFError("the policy does not record its training data: pass --train-data (the baselines use its rows)")
    if not Path(path).is_dir():
        raise AQFError(f"the policy's training data '{path}' is not there: pass --train-data DIR")
    table, _ = load_labeled_dataset(path, cfg.data)
    return str(Path(path).resolve()), table


def open_loop_report(
    checkpoint: str,
    data: str,
    out: str | Path,
    rows: int = 0,
    train_data: str | None = None,
    preset: str | None = None,
    overrides: list[str] | None = None,
    device: str = "cpu",
    show_progress: bool = True,
) -> dict:
    """Scores the policy folder ``checkpoint`` on ``rows`` rows of the dataset ``data`` (0: all;
    else a subset drawn by the config's seed) and writes ``OUT/open_loop-DATANAME.json`` and its
    Markdown twin (``out``: an evaluation folder). Returns ``{"identity", "model", "open_loop",
    "path"}``; ``open_loop`` is
    :func:`aqf.eval.open_loop.open_loop_scores`'s dict plus ``direction_agreement_interval`` and
    ``majority_direction_baseline_interval`` (Wilson 95% over the rows with motion)."""
    from tqdm import tqdm

    from aqf.data.provenance import load_labeled_dataset
    from aqf.eval.evaluate import load_for_eval, model_name
    from aqf.eval.open_loop import evaluate_open_loop, majority_direction, mean_chunk
    from aqf.model.policy_data import check_policy_table
    from aqf.model.sequence import SequenceBuilder

    if rows < 0:
        raise AQFError(f"rows must be >= 0 (0: every row), got {rows}")
    if Path(out).exists() and not Path(out).is_dir():
        raise AQFError(f"--out '{out}' is a file, not an evaluation folder")
    out = Path(out) / f"open_loop-{Path(data).resolve().name}.json"
    lp, cfg = load_for_eval(checkpoint, preset, list(overrides or []), device)
    table, manifest = load_labeled_dataset(data, cfg.data)
    check_policy_table(table, str(data))
    if len(table) == 0:
        raise AQFError(f"dataset '{data}' has no rows")
    train_path, train_t = _training_table(lp, train_data, cfg)
    n = len(table) if rows == 0 else min(rows, len(table))
    head = lp.model.cfg.head
    identity = {
        "checkpoint": str(Path(checkpoint).resolve()),
        "checkpoint_step": lp.meta.get("step"),
        "data": str(Path(data).resolve()),
        "data_identity": (manifest or {}).get("identity"),
        "train_data": train_path,
        "rows": n,
        "seed": cfg.seed,
        "sampling": {"num_samples": head.num_samples, "sampler": head.sampler, "inference_steps": head.inference_steps},
    }
    if out.is_file():
        old = json.loads(out.read_text())
        if old.get("identity") == identity:
            return {**old, "path": str(out)}
        diff = sorted(k for k in identity if old.get("identity", {}).get(k) != identity[k])
        raise AQFError(
            f"'{out}' holds an open-loop report with other settings ({', '.join(diff)} differ): "
            "choose another --out (nothing was changed)"
        )
    builder = SequenceBuilder(lp.model.processor, cfg.backbone)
    name = model_name(lp.model.cfg, lp.meta["routing"])
    with tqdm(total=n, unit="row", desc=f"open loop {name}", disable=not show_progress, dynamic_ncols=True) as bar:
        res = evaluate_open_loop(
            lp.model,
            builder,
            table,
            n,
            cfg.seed,
            mean_chunk(train_t),
            majority=majority_direction(train_t),
            progress=bar.update,
        )
    motion = int(res.get("rows_with_motion", 0))
    res["direction_agreement_interval"] = _interval(
        res.get("direction_agreement"), motion, res.get("direction_agreement_clusters")
    )
    res["majority_direction_baseline_interval"] = _interval(
        res.get("majority_direction_baseline_agreement"), motion, res.get("majority_direction_baseline_clusters")
    )
    report = {
        "identity": identity,
        "model": name,
        "interface": lp.meta["interface"],
        "routing": lp.meta["routing"],
        "open_loop": res,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, report)
    atomic_write_text(out.with_suffix(".md"), report_markdown(report))
    return {**report, "path": str(out)}


def _pct(iv: dict | None) -> str:
    if iv is None:
        return "n/a"
    return f"{100 * iv['rate']:.1f}% [{100 * iv['lo']:.1f}, {100 * iv['hi']:.1f}] ({iv['k']}/{iv['n']})"


def report_markdown(report: dict) -> str:
    """The report as Markdown: the direction and distance numbers beside their baselines, then the
    left-right separation per level."""
    r, ident = report["open_loop"], report["identity"]
    lines = [
        f"# Open loop: {report['model']} on {Path(ident['data']).name}",
        "",
        f"{ident['rows']} rows ({r.get('rows_with_motion', 0)} with motion) of `{ident['data']}`; the labeled "
        f"instruction teacher-forced; medoid of {r['num_samples']} {r['sampler']} samples "
        f"({r['inference_steps']} steps); checkpoint step {ident['checkpoint_step']}. Wilson 95% intervals.",
        "",
        "| measure | policy | baseline |",
        "|---|---|---|",
        f"| direction agreement | {_pct(r.get('direction_agreement_interval'))} | always "
        f"'{r.get('majority_direction')}': {_pct(r.get('majority_direction_baseline_interval'))} |",
    ]
    if "ade_m" in r:
        base = r.get("mean_chunk_baseline_ade_m")
        lines.append(f"| ADE (m) | {r['ade_m']:.3f} | mean chunk: {'n/a' if base is None else f'{base:.3f}'} |")
        lines.append(f"| FDE (m) / best-of-N ADE (m) | {r['fde_m']:.3f} / {r['min_ade_m']:.3f} | |")
    groups = r.get("direction_agreement_by_template")
    if groups:
        lines += ["", "By label template (rows with motion):", "", "| template | rows | direction agreement |"]
        lines.append("|---|---|---|")
        lines += [f"| {g} | {v['rows']} | {100 * v['direction_agreement']:.1f}% |" for g, v in groups.items()]
    lr = r.get("left_right")
    if lr:
        c = lr["rows"]
        lines += [
            "",
            f"Left vs right ({c['left']} left, {c['right']} right, {c['neutral']} 'move forward' rows):",
            "",
            "| level | cosine | centred cosine | linear probe (CV) | Fisher |",
            "|---|---|---|---|---|",
        ]
        for lv, title in LEVEL_NAMES.items():
            if lv in lr:
                s = lr[lv]
                lines.append(
                    f"| {title} | {s['cosine']:.3f} | {s['centred_cosine']:.3f} | "
                    f"{100 * s['probe_accuracy']:.0f}% | {s['fisher']:.2f} |"
                )
    return "\n".join(lines) + "\n"
