"""metrics.json of docs/results/policy-3k from standalone policy runs (``aqf train policy --out RUN``,
then ``aqf eval open-loop --checkpoint RUN/policy --data VAL`` and ``aqf eval probes --checkpoint
RUN/policy``, both writing to RUN/eval), in the layout of docs/results/policy-study-2026-12-21/metrics.json and
with issue 17's bars evaluated per policy:

    .venv/bin/python docs/results/policy-3k/metrics_from_runs.py OUT.json "WHAT RAN" reference=RUN [df_full=RUN ...]
"""

import json
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy-study-2026-12-21"))
from metrics_from_study import bars  # noqa: E402  (the same bars as the study's metrics.json)

from aqf.reproduce.report_policies import VAL_KEYS  # noqa: E402  (the study's val fields)

COMMANDS = (
    "aqf train policy --preset study --backbone runs/study/backbone/backbone --data runs/study/data/train "
    "--val runs/study/data/val --interface action_qformer --routing action_update_blocked --steps 3000 "
    "--out runs/pe-e2e/aqf-ref-3k  # at 25d08ba",
    "OMP_NUM_THREADS=1 aqf train policy ... --interface {direct_fusion,action_qformer} --routing full_update "
    "--steps 3000 --out runs/pe-e2e/{direct_fusion,action_qformer}-full-3k  # at 3b934d8, both at once",
    "aqf eval open-loop --checkpoint RUN/policy --data runs/study/data/val --train-data runs/study/data/train",
    "aqf eval probes --checkpoint RUN/policy  # rerun at 08966f4 on the reference to add the probe baselines",
    "python docs/results/policy-3k/metrics_from_runs.py docs/results/policy-3k/metrics.json WHAT reference=RUN ...",
)


def read(path: Path) -> dict:
    if not path.is_file():
        sys.exit(f"error: {path} is missing (train, then run aqf eval open-loop and aqf eval probes)")
    return json.loads(path.read_text())


def entry(run: Path) -> dict:
    train = read(run / "metrics.json")
    config = read(run / "run.json")["config"]
    ol = read(run / "eval" / "open_loop-val.json")["open_loop"]
    probes = read(run / "eval" / "probes" / "metrics.json")
    iface = train["interface"]
    val = {k: ol[k] for k in VAL_KEYS if k in ol}
    val["majority_direction_baseline"] = ol.get("majority_direction_baseline_agreement")
    val["source"] = "every val row (aqf eval open-loop)"
    act = (ol.get("left_right") or {}).get("action") or {}
    out = {
        "run": run.name,
        "interface": iface,
        "routing": train["routing"],
        "image_position": config["policy"][iface]["image_position"],
        "steps": train["steps"],
        "effective_batch": train["effective_batch"],
        "train_seconds": train["train_seconds"],
        "val": val,
        "lr_cosine_action": act.get("cosine"),
        "lr_centred_cosine_action": act.get("centred_cosine"),
        "lr_probe_action": act.get("probe_accuracy"),
        "left_right": ol.get("left_right"),
        "probes": {f: v["correctness"]["value"] for f, v in probes["families"].items()},
        "probe_intervals": {f: v["correctness"] for f, v in probes["families"].items()},
    }
    out["probes"]["all"] = probes["overall"]["correctness"]["value"]
    out["probe_baselines"] = probes.get("baselines")  # aqf.eval.probe_baselines, the same probe items
    out["bars"] = bars(out)
    return out


def write_metrics(out: str, what: str, runs: tuple[str, ...], commands, read=lambda key, run: entry(run)) -> dict:
    """OUT.json from KEY=RUN_DIR arguments (``read(key, run)`` gives each one's entry), the
    commands and the machine; prints each entry's bars."""
    res: dict = {"what": what}
    for arg in runs:
        key, sep, path = arg.partition("=")
        if not sep:
            sys.exit(f"error: expected KEY=RUN_DIR, got {arg!r}")
        res[key] = read(key, Path(path))
    res["commands"] = list(commands)
    res["machine"] = {"cpu_cores": 2, "gpu": None, "platform": platform.platform()}
    Path(out).write_text(json.dumps(res, indent=1))
    keys = [a.partition("=")[0] for a in runs if "bars" in res[a.partition("=")[0]]]
    print(json.dumps({k: {b: x["met"] for b, x in res[k]["bars"].items()} for k in keys}, indent=1))
    return res


def main(out: str, what: str, *runs: str) -> None:
    write_metrics(out, what, runs, COMMANDS)


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
