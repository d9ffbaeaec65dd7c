"""metrics.json of docs/results/goal-side: the 3000-step reference policy on the study backbone
without the system turn, in the layout (and with the bars) of docs/results/policy-3k/metrics.json:

    .venv/bin/python docs/results/goal-side/metrics_from_run.py OUT.json reference=RUN [warm=RUN]

``warm=RUN``: the same training rerun with Inductor's compile cache warm; only its training time and
loss are read (it was not evaluated).
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy-3k"))
from metrics_from_runs import entry, write_metrics  # noqa: E402  (the same fields and bars as policy-3k)

COMMANDS = (
    "aqf reproduce --preset study --seeds 1 --jobs 2 --out runs/study  # stopped after its backbone stage",
    "aqf train policy --preset study --backbone runs/study/backbone/backbone --data runs/study/data/train "
    "--val runs/study/data/val --interface action_qformer --routing action_update_blocked --steps 3000 "
    "--out runs/s46/aqf-ref-3k",
    "aqf eval open-loop --checkpoint RUN/policy --data runs/study/data/val --train-data runs/study/data/train",
    "aqf eval probes --checkpoint RUN/policy",
    "the same aqf train policy command again, --out runs/s46/aqf-ref-3k-warm (Inductor's cache warm)",
    "python docs/results/goal-side/metrics_from_run.py docs/results/goal-side/metrics.json reference=RUN warm=RUN",
)


def warm_entry(run: Path) -> dict:
    m = json.loads((run / "metrics.json").read_text())
    keys = ("steps", "train_seconds", "train_loss", "compiled", "effective_batch")
    return {"run": run.name, **{k: m[k] for k in keys}}


def main(out: str, *runs: str) -> None:
    what = "issue 17: the study's reference policy at 3000 steps, backbone without the system turn"
    write_metrics(out, what, runs, COMMANDS, lambda key, run: warm_entry(run) if key == "warm" else entry(run))


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(*sys.argv[1:])
