"""metrics.json of docs/results/policy-study: the study backbone built with side-naming labels
(the study preset as it ships since ``80a033c``) and three 3000-step policies on it, in the layout
and with the bars of docs/results/policy-3k/metrics.json, plus the backbone's own instruction
competence and each policy's ``move_towards`` split by wording:

    .venv/bin/python docs/results/policy-study/metrics_from_runs.py OUT.json STUDY \
        reference=RUN df_full=RUN aqf_full=RUN

STUDY is the ``aqf reproduce`` folder that made the backbone and data (its ``stages.json`` and
``backbone/metrics.json`` are read); RUN a policy run folder evaluated with ``aqf eval open-loop``
and ``aqf eval probes``; ``RUN.side-split.json`` beside it, when present, comes from
docs/results/goal-side/policy_side_split.py.
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy-3k"))
from metrics_from_runs import entry, write_metrics  # noqa: E402  (the same fields and bars as policy-3k)

COMMANDS = (
    "aqf reproduce --preset study --seeds 1 --jobs 2 --out runs/study --until backbone",
    "aqf train policy --preset study --backbone runs/study/backbone/backbone --data runs/study/data/train "
    "--val runs/study/data/val --interface action_qformer --routing action_update_blocked --steps 3000 "
    "--out runs/s49/aqf-ref-3k  # alone, 2 threads",
    "OMP_NUM_THREADS=1 aqf train policy ... --interface {direct_fusion,action_qformer} --routing full_update "
    "--steps 3000 --out runs/s49/{df,aqf}-full-3k  # both at once, one thread each",
    "aqf eval open-loop --checkpoint RUN/policy --data runs/study/data/val --train-data runs/study/data/train",
    "aqf eval probes --checkpoint RUN/policy",
    "python docs/results/goal-side/policy_side_split.py RUN/policy runs/study/data/val RUN.side-split.json",
    "python docs/results/policy-study/metrics_from_runs.py docs/results/policy-study/metrics.json runs/study "
    "reference=runs/s49/aqf-ref-3k df_full=runs/s49/df-full-3k aqf_full=runs/s49/aqf-full-3k",
)


def policy_entry(run: Path) -> dict:
    out = entry(run)
    split = run.parent / f"{run.name}.side-split.json"
    if split.is_file():
        s = json.loads(split.read_text())
        out["move_towards_by_side_word"] = {"rows": s["rows"], **s["by_side_word"]}
    return out


def backbone_entry(study: Path) -> dict:
    m = json.loads((study / "backbone" / "metrics.json").read_text())
    stages = json.loads((study / "stages.json").read_text())
    keep = ("rows", "direction_accuracy", "majority_direction_baseline", "majority_direction", "ood_rate")
    return {
        "steps": m["steps"],
        "train_seconds": m["train_seconds"],
        "instruction": {split: {k: v[k] for k in keep} for split, v in m["instruction"].items()},
        "goal_grounding": {
            split: {k: v[k] for k in ("grounding_accuracy", "grounding_majority_baseline")}
            for split, v in m["eval"].items()
        },
        "stage_seconds": {name: st.get("seconds") for name, st in stages["stages"].items()},
    }


def main(out: str, study: str, *runs: str) -> None:
    what = (
        "issue 17 at study scale with side-naming labels: aqf reproduce --preset study --seeds 1 stopped after its "
        "backbone (960 / 128 / 128 episodes), three 3000-step policies on it; this project's 2-core CPU, no GPU"
    )
    res = write_metrics(out, what, runs, COMMANDS, lambda key, run: policy_entry(run))
    res["backbone"] = backbone_entry(Path(study))
    Path(out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
