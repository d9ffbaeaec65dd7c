"""The lever study's table (``table.md``) from the JSON files here and the two baselines in ``..``:

    python docs/results/goal-side/levers/table.py

For each run: ``z``'s held-out logistic readout of the goal's side and the policy's medoid direction,
on the 413 held-out ``move_towards`` rows and on the 348 of them whose words name only the object
(Wilson 95% intervals on the latter), the last 50 steps' denoising loss and the training seconds.
"""

from __future__ import annotations

import json
from pathlib import Path

from aqf.eval.metrics import wilson_interval

HERE = Path(__file__).resolve().parent

# (file, what changed against the reference probe: 1000 steps of the study preset's policy loss)
RUNS = [
    ("init-1step.json", "1 step (the interface as initialised)"),
    ("../policy-loss-draws8.json", "**reference**: epsilon, 8 noise draws, batch 16, 1000 steps"),
    ("../policy-loss-draws32.json", "32 noise draws"),
    ("eps-4000.json", "4000 steps"),
    ("pred-sample.json", "`prediction_type=sample` (the clean chunk)"),
    ("pred-v.json", "`prediction_type=v_prediction`"),
    ("constant-lr.json", "constant rate after warm-up (`lr_scheduler=constant_with_warmup`)"),
    ("lr15.json", "action side's rate x3 (`action_lr_scale=15`, 3e-3)"),
    ("batch64.json", "batch 64 (4x the rows per step)"),
    ("goal-rows.json", "trained on the 3219 `move_towards` rows only"),
    ("query-only.json", "`query_only` (z from the queries alone)"),
    ("std.json", "actions standardised per (step, dim)"),
    ("layer2.json", "instruction states from LM layer 2"),
    ("layer4.json", "instruction states from LM layer 4 (the last)"),
    ("aux1.json", "+ deterministic chunk regression from the condition (weight 1)"),
    ("auxdir1.json", "+ cross-entropy of the chunk's direction from z (weight 1)"),
    ("auxdir1-3000.json", "+ cross-entropy of the chunk's direction from z (weight 1), 3000 steps"),
    ("oracle.json", "the chunk's direction given to the head (z + its embedding)"),
]


def pct(x: float | None) -> str:
    return "" if x is None else f"{100 * x:.1f}%"


def interval(x: float | None, n: int) -> str:
    if x is None:
        return ""
    lo, hi = wilson_interval(round(x * n), n)
    return f"{100 * x:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def entry(path: Path) -> dict:
    d = json.loads(path.read_text())
    if "interfaces" in d:
        return d["interfaces"]["action_qformer"]["policy_loss_then_linear"]
    return d  # variants.py's oracle: the medoid only


def main() -> str:
    ref = json.loads((HERE / RUNS[1][0]).read_text())  # the rows and majority baselines of every run
    no_side_rows = ref["val_rows"] - ref["val_rows_with_side_word"]
    majority, majority_no_side = ref["majority_baseline"], ref["majority_baseline_no_side_word"]
    lines = [
        "| run (AQF, study preset, frozen cached features) "
        f"| z readout, {no_side_rows} rows naming only the object | z readout, all {ref['val_rows']} "
        f"| medoid direction, {no_side_rows} rows | medoid, all {ref['val_rows']} | loss, last 50 steps | train s |",
        "|---|---|---|---|---|---|---|",
        f'| always "{ref["majority_direction"]}" | {pct(majority_no_side)} | {pct(majority)} '
        f"| {pct(majority_no_side)} | {pct(majority)} | | |",
    ]
    for name, what in RUNS:
        path = HERE / name
        if not path.exists():
            lines.append(f"| {what} | not run | | | | | |")
            continue
        e = entry(path)
        val, med = e.get("val", {}), e["policy_medoid_direction"]
        lines.append(
            f"| {what} | {interval(val.get('no_side_word'), no_side_rows)} | {pct(val.get('all'))} "
            f"| {interval(med['no_side_word'], no_side_rows)} | {pct(med['all'])} "
            f"| {e['loss_last_50']:.4f} | {e['train_seconds']:.0f} |"
        )
    text = "\n".join(lines) + "\n"
    (HERE / "table.md").write_text(text)
    return text


if __name__ == "__main__":
    print(main())
