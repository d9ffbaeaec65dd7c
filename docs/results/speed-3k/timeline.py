"""Where a policy run's time goes, from its progress bar: the elapsed time at chosen steps of
``aqf train policy``'s log (tqdm's ``N/TOTAL [MM:SS<``), and the seconds per step between them.

    python docs/results/speed-3k/timeline.py RUN.train.log OUT.json [EPOCH_STEPS]

``EPOCH_STEPS`` (default 680: 10,869 study rows at 16 a step) splits the first epoch, whose rows
are read, decoded and encoded on first use, from the later ones, which come from the encode cache.
"""

from __future__ import annotations

import json
import re
import sys


def elapsed_by_step(text: str) -> tuple[dict[int, int], int]:
    """The first elapsed time (s) the training bar (the one with the most steps; the log has
    others, e.g. writing shards) printed for each step, and the run's total steps."""
    bars: dict[int, dict[int, int]] = {}
    for n, tot, clock in re.findall(r" (\d+)/(\d+) \[([0-9:]+)<", text.replace("\r", "\n")):
        parts = [int(x) for x in clock.split(":")]
        secs = parts[-1] + 60 * parts[-2] + (3600 * parts[-3] if len(parts) > 2 else 0)
        bars.setdefault(int(tot), {}).setdefault(int(n), secs)
    if not bars:
        return {}, 0
    total = max(bars)
    return bars[total], total


def main() -> None:
    log, out = sys.argv[1], sys.argv[2]
    epoch = int(sys.argv[3]) if len(sys.argv) > 3 else 680
    seen, total = elapsed_by_step(open(log, encoding="utf-8", errors="replace").read())
    if not seen:
        raise SystemExit(f"{log}: no progress-bar lines")

    def at(step: int) -> tuple[int, int]:
        k = min(seen, key=lambda s: abs(s - step))
        return k, seen[k]

    marks = [at(s) for s in (1, 10, epoch, epoch + 20, total)]
    (s1, t1), (s10, t10), (se, te), (se2, te2), (sn, tn) = marks
    res = {
        "log": log,
        "total_steps": total,
        "elapsed_s_at_step": {str(k): v for k, v in marks},
        "first_step_s": t1,  # model set-up inside the trainer, compiling, the first rows
        "first_epoch_s_per_step": (te - t10) / max(1, se - s10),
        "later_s_per_step": (tn - te2) / max(1, sn - se2),
        "bar_total_s": tn,
    }
    with open(out, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
