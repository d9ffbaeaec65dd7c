"""Two VL-pretrained backbones side by side, from their ``aqf train backbone`` metrics.json:
phase 1's tower scores, grounding answers and generated instructions, held-out training domain and
shifted domain (docs/results/tower-shift).

Usage: python backbone_table.py NAME=METRICS.json NAME=METRICS.json [...] > table.md
"""

from __future__ import annotations

import json
import sys

from aqf.eval.metrics import wilson_interval


def pct(x: float) -> str:
    return f"{100 * x:.1f}%"


ROWS = [
    ("tower: object-token category accuracy, held out", lambda m: pct(m["vision"]["heldout"]["object_token_accuracy"])),
    ("tower: object-token category accuracy, shifted", lambda m: pct(m["vision"]["shifted"]["object_token_accuracy"])),
    ("tower: presence F1, shifted", lambda m: f"{m['vision']['shifted']['presence_f1']:.3f}"),
    (
        "grounding answers, held out [95% interval] (majority)",
        lambda m: _with_base(m["eval"]["train_domain_heldout"], "grounding"),
    ),
    ("grounding answers, shifted [95% interval] (majority)", lambda m: _with_base(m["eval"]["shifted"], "grounding")),
    (
        "grounding, shifted, colour and category questions",
        lambda m: pct(m["eval"]["shifted"]["grounding_accuracy_by_question"]["colour and category"]),
    ),
    (
        "generated instruction's direction, val [95% interval] (majority)",
        lambda m: _with_base(m["instruction"]["val"], "direction"),
    ),
    (
        "generated instruction's direction, shifted [95% interval] (majority)",
        lambda m: _with_base(m["instruction"]["shifted"], "direction"),
    ),
    ("generated instruction, exact match: val / shifted", lambda m: _pair(m, "exact_match")),
    ("generated instruction out of distribution: val / shifted", lambda m: _pair(m, "ood_rate")),
    ("VL phase: steps, training seconds", lambda m: f"{m['steps']}, {m['train_seconds']:.0f} s"),
]


def _with_base(block: dict, kind: str) -> str:
    """The rate with its Wilson 95% interval over the block's rows, and the majority answer's rate."""
    base = block[f"{kind}_majority_baseline"] if kind == "grounding" else block["majority_direction_baseline"]
    rate, n = block[f"{kind}_accuracy"], block["rows"]
    lo, hi = wilson_interval(round(rate * n), n)
    return f"{pct(rate)} [{100 * lo:.1f}, {100 * hi:.1f}] ({pct(base)})"


def _pair(m: dict, key: str) -> str:
    return f"{pct(m['instruction']['val'][key])} / {pct(m['instruction']['shifted'][key])}"


def main(args: list[str]) -> None:
    if len(args) < 2 or any("=" not in a for a in args):
        sys.exit(__doc__)
    named = [a.split("=", 1) for a in args]
    runs = [(name, json.loads(open(path).read())) for name, path in named]
    print("| | " + " | ".join(name for name, _ in runs) + " |")
    print("|---" * (len(runs) + 1) + "|")
    for label, cell in ROWS:
        print(f"| {label} | " + " | ".join(cell(m) for _, m in runs) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
