"""Policies side by side from their ``aqf eval open-loop`` and ``aqf eval probes`` outputs: issue 17's
bars, and every probe family per domain (docs/results/tower-shift).

Usage: python policy_table.py NAME=RUN,OPEN_LOOP_DIR,PROBES_DIR [...] > table.md
  RUN: the ``aqf train policy`` folder (metrics.json); OPEN_LOOP_DIR holds open_loop-val.json;
  PROBES_DIR holds probes/metrics.json.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def interval(c: dict) -> str:
    """A rate with its Wilson 95% interval (the probes' ``value`` or the open-loop report's ``rate``)."""
    rate = c["value"] if "value" in c else c["rate"]
    return f"{100 * rate:.1f}% [{100 * c['lo']:.1f}, {100 * c['hi']:.1f}]"


def _lr(action: dict) -> str:
    return f"{action['cosine']:.3f} ({action['centred_cosine']:.3f}; {100 * action['probe_accuracy']:.1f}%)"


def read(spec: str) -> tuple[str, dict, dict, dict]:
    name, sep, dirs = spec.partition("=")
    parts = dirs.split(",")
    if not sep or len(parts) != 3:
        sys.exit(__doc__)
    run, ol, pr = (Path(p) for p in parts)
    return (
        name,
        json.loads((run / "metrics.json").read_text()),
        json.loads((ol / "open_loop-val.json").read_text())["open_loop"],
        json.loads((pr / "probes" / "metrics.json").read_text()),
    )


def main(specs: list[str]) -> None:
    if not specs:
        sys.exit(__doc__)
    runs = [read(s) for s in specs]
    rows = [
        ("steps, training seconds", lambda t, o, p: f"{t['steps']}, {t['train_seconds']:.0f} s"),
        (
            "medoid direction agreement, val (majority direction)",
            lambda t, o, p: (
                f"{interval(o['direction_agreement_interval'])} "
                f"({100 * o['majority_direction_baseline_agreement']:.1f}%)"
            ),
        ),
        (
            "`move_towards` rows",
            lambda t, o, p: f"{100 * o['direction_agreement_by_template']['move_towards']['direction_agreement']:.1f}%",
        ),
        ("ADE (mean chunk)", lambda t, o, p: f"{o['ade_m']:.3f} m ({o['mean_chunk_baseline_ade_m']:.3f} m)"),
        (
            "L/R cosine at Action (centred; probe)",
            lambda t, o, p: _lr(o["left_right"]["action"]),
        ),
    ]
    families = list(runs[0][3]["families"])
    for fam in families:
        rows.append((f"probe `{fam}`, all samples", lambda t, o, p, f=fam: interval(p["families"][f]["correctness"])))
        for dom in runs[0][3]["families"][fam].get("by_domain", {}):
            rows.append(
                (
                    f"probe `{fam}`, {dom} domain",
                    lambda t, o, p, f=fam, d=dom: interval(p["families"][f]["by_domain"][d]["correctness"]),
                )
            )
    print("| | " + " | ".join(r[0] for r in runs) + " |")
    print("|---" * (len(runs) + 1) + "|")
    for label, cell in rows:
        print(f"| {label} | " + " | ".join(cell(t, o, p) for _, t, o, p in runs) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
