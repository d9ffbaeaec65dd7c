"""Which stages a study has, and what each one runs (DESIGN data flow: sim -> data -> model ->
train -> eval -> analysis -> report).

Default study: data (train, val, shifted) -> the closed-loop reference agents (no policy) -> VL
pretraining of the backbone -> direct fusion and the
Action QFormer under ``full_update`` (evaluated) and under ``action_update_blocked`` (each
interface's reference for the mechanistic analysis) -> each policy's open-loop report on the whole
val split -> fixed-instruction probes (the evaluated runs and the references) -> closed-loop
evaluation on the four scenarios in the shifted domain, generated and given instructions ->
comparison -> analysis -> report. ``reproduce.full`` adds the other two routing settings (analysed) and the four Action
QFormer ablations (evaluated). ``reproduce.seeds`` repeats training and evaluation per seed.

    study = Study.create("tiny", "runs/demo", overrides=[])
    run_stages(study.root, plan(study))
"""

from __future__ import annotations

from aqf.config import load_config
from aqf.errors import AQFError
from aqf.reproduce.stages import Stage
from aqf.reproduce.study import INTERFACES, MAIN_ROUTING, RunSpec, Study, run_specs
from aqf.tracking import check_installed
from aqf.train.configuration_train import check_tower_start

BASELINES_KEY = "baselines"


# ------------------------------------------------------------------------------ stage bodies
def _data_stage(study: Study, split: str, n: int):
    def run() -> dict:
        from aqf.data.card import label_stats
        from aqf.data.generate import generate_split
        from aqf.data.store import load_dataset_dir

        res = generate_split(split, n, study.data(split), study.cfg)
        st = label_stats(load_dataset_dir(res.root)[0])
        return {
            "episodes": n,
            "rows": res.rows,
            "scenes": st["scenes"],
            "template": st["template"],
            "direction": st["direction"],
        }

    return run


def _vision_stage(study: Study):
    def run() -> dict:
        from aqf.train.pretrain_vision import pretrain_vision

        # the folder the backbone stage's phase 1 uses: it finds the tower finished and reuses it
        m = pretrain_vision(study.root / "backbone" / "vision", study.backbone_config())
        return {k: m.get(k) for k in ("steps", "train_seconds", "render_seconds")}

    return run


def _backbone_stage(study: Study):
    def run() -> dict:
        from aqf.train.pretrain_backbone import pretrain_backbone

        m = pretrain_backbone(
            study.data("train"),
            study.root / "backbone",
            study.backbone_config(),
            val=study.data("val"),
            shifted=study.data("shifted"),
            steps=study.cfg.reproduce.backbone_steps,
        )
        return {k: m[k] for k in ("steps", "train_loss", "train_seconds", "train_rows")} | {
            "vision": m.get("vision"),
            "eval": m["eval"],
            "instruction": {
                k: {
                    s: v[s]
                    for s in ("direction_accuracy", "majority_direction_baseline", "name_the_goal_baseline", "ood_rate")
                }
                for k, v in m.get("instruction", {}).items()
            },
        }

    return run


def _train_stage(study: Study, seed: int, spec: RunSpec):
    def run() -> dict:
        from aqf.train.train_policy import train_policy

        m = train_policy(
            study.data("train"), study.train_dir(seed, spec), study.policy_config(seed, spec), val=study.data("val")
        )
        return {k: m.get(k) for k in ("steps", "train_loss", "train_seconds", "train_rows", "open_loop")}

    return run


def _closed_loop_stage(study: Study, seed: int, spec: RunSpec):
    def run() -> dict:
        from aqf.eval.evaluate import evaluate_closed_loop

        # the reference agents run in their own stage (_baselines_stage), on the same episodes
        res = evaluate_closed_loop(
            str(study.train_dir(seed, spec) / "policy"),
            study.eval_dir(seed, spec),
            overrides=study.eval_overrides() + ["eval.closed_loop.baselines=false"],
        )
        return {"timing": res.get("timing"), "episodes_per_scenario": res.get("episodes_per_scenario")}

    return run


def _baselines_stage(study: Study):
    def run() -> dict:
        from aqf.eval.evaluate import evaluate_baselines

        # no policy: the study's own settings and eval scale, the episodes every policy runs
        res = evaluate_baselines(study.baselines_dir(), study.preset, study.overrides + study.eval_overrides())
        return {"episodes_per_scenario": res.get("episodes_per_scenario"), "agents": sorted(res.get("baselines", {}))}

    return run


def _open_loop_stage(study: Study, seed: int, spec: RunSpec):
    def run() -> dict:
        from aqf.eval.open_loop_report import open_loop_report

        rep = open_loop_report(
            str(study.train_dir(seed, spec) / "policy"),
            str(study.data("val")),
            study.eval_dir(seed, spec),
            rows=0,
            train_data=str(study.data("train")),
            overrides=study.eval_overrides(),
        )
        ol = rep["open_loop"]
        return {
            k: ol.get(k) for k in ("rows_with_motion", "direction_agreement", "majority_direction_baseline_agreement")
        }

    return run


def _probe_stage(study: Study, seed: int, spec: RunSpec):
    def run() -> dict:
        from aqf.eval.evaluate import evaluate_probes

        res = evaluate_probes(
            str(study.train_dir(seed, spec) / "policy"), study.eval_dir(seed, spec), overrides=study.eval_overrides()
        )
        return {f: v["correctness"]["value"] for f, v in res.get("probes", {}).get("families", {}).items()}

    return run


def _compare_stage(study: Study, seed: int):
    def run() -> dict:
        from aqf.eval.results import compare_runs

        runs = [study.eval_dir(seed, s) for s in study.evaluated()] + study.baseline_runs()
        # the reference agents' folder last: the tables take the baselines of the first run that has them
        compare_runs([str(d) for d in runs], study.compare_dir(seed))
        return {}

    return run


def _analysis_stage(study: Study, seed: int):
    def run() -> dict:
        from aqf.analysis.analyze import analyze

        res = analyze(
            [study.train_dir(seed, s) for s in study.analysed()],
            study.data(study.cfg.reproduce.analysis_split),
            study.analysis_dir(seed),
            study.cfg.analysis,
            study.cfg.seed,
        )
        return {"rows": res["rows"]}

    return run


def _report_stage(study: Study):
    def run() -> dict:
        from aqf.reproduce.report import summary_numbers, write_report
        from aqf.tracking import log_summary

        paths = write_report(study)
        log_summary(study.cfg.train.report_to, study.root, f"reproduce:{study.root.name}", summary_numbers(study))
        return {k: str(v) for k, v in paths.items()}

    return run


def plan(study: Study) -> list[Stage]:
    """The study's stages in order, each with an expected cost for the ETA (seconds on the 2-core CPU,
    from the measured tiny study)."""
    cfg, rc = study.cfg, study.cfg.reproduce
    check_installed(cfg.train.report_to)  # a missing tracker fails before any stage
    if rc.backbone_steps != 0 and not rc.backbone_steps and not cfg.train.backbone.steps:
        raise AQFError("reproduce.backbone_steps and train.backbone.steps are both unset")
    stages = [
        Stage(
            f"data/{split}",
            f"generate the {split} data split ({n} episodes)",
            _data_stage(study, split, n),
            0.35 * n + 3,  # the demo's 192 train episodes: 67 s (2026-12-24)
            needs=(),
        )
        for split, n in (("train", rc.train_episodes), ("val", rc.val_episodes), ("shifted", rc.shifted_episodes))
    ]
    data_keys = tuple(s.key for s in stages)
    trained_from = data_keys
    ev = study.eval_overrides()
    probe_cfg = load_config(study.preset, study.overrides + ev).eval
    cl = probe_cfg.closed_loop
    # one control step of a scripted agent ~20 ms, most of it rendering (the demo: 132 s for the
    # three agents, 4 scenarios x 2 modes x 12 episodes each, beside phase 1)
    stages.append(
        Stage(
            BASELINES_KEY,
            "closed-loop reference agents (oracle, always turn left, visible-goal rule)",
            _baselines_stage(study),
            3 * len(cl.scenarios) * 2 * cl.episodes * cl.max_control_steps * 0.02 + 10,
            needs=(),
        )
    )
    if rc.backbone_steps != 0:
        steps = rc.backbone_steps or cfg.train.backbone.steps
        bcfg = study.backbone_config()
        check_tower_start(bcfg.train, bcfg.backbone.source)  # a frozen random tower fails before any stage
        vc = bcfg.train.vision
        vision = vc.steps_for(cfg.backbone.source)
        frames = (vc.scenes + 2 * vc.eval_scenes) * vc.views_per_scene if vision else 0
        train_frames = vc.scenes * vc.views_per_scene
        domains = " + ".join(vc.domains)
        if vision:
            # phase 1 renders its own frames (no data split), so it runs beside the data stages
            # under --jobs; the backbone stage then reuses its finished folder. Measured on the
            # 2-core CPU (the demo, 2026-12-24): ~0.53 s per vision step (batch 32, 1 thread), ~9 ms
            # per rendered frame (2 render processes)
            stages.insert(
                0,
                Stage(
                    "vision",
                    f"pretrain the vision tower ({vision} steps on {train_frames} rendered {domains} frames, "
                    f"{frames - train_frames} held out)",
                    _vision_stage(study),
                    0.53 * vision + 0.009 * frames + 10,
                    needs=(),
                ),
            )
        # a VL example ~15 ms with the tower frozen (its features cached: 282.5 s for the demo's
        # 600 x 32, 2026-12-24) and ~30 ms with it training
        pc = bcfg.train.backbone
        vl = steps * pc.batch_size * (0.015 if pc.vision_lr_scale == 0 else 0.03)
        needs = data_keys + (("vision",) if vision else ())
        # the backbone waits for the closed-loop reference agents (it does not read them): under
        # --jobs they fill the core that phase 1 leaves idle once the data splits are done, and the
        # backbone keeps every core (a stage that could run beside it would halve its threads)
        stages.append(
            Stage(
                "backbone",
                f"VL-pretrain the backbone ({steps} steps)",
                _backbone_stage(study),
                vl + 20,
                needs=needs,
                after=(BASELINES_KEY,),
            )
        )
        trained_from = ("data/train", "data/val", "backbone")
    cl_cost = len(cl.scenarios) * 2 * cl.episodes * cl.max_control_steps / 15.0 + 20
    pr_cost = 3 * len(probe_cfg.probes.scene_seeds) * probe_cfg.probes.views * len(probe_cfg.probes.domains) * 2.0 + 10
    for seed in study.seeds:
        for spec in study.specs:
            stages.append(
                Stage(
                    f"train/seed{seed}/{spec.name}",
                    f"train {spec.name} (seed {seed}, {study.policy_steps} steps)",
                    _train_stage(study, seed, spec),
                    0.6 * study.policy_steps + 15,
                    needs=trained_from,
                )
            )
        # every policy's open-loop report on the whole val split (training reports its first
        # train.policy.eval_rows rows): the given-instruction bars of each run, reference included
        for spec in study.specs:
            stages.append(
                Stage(
                    f"open_loop/seed{seed}/{spec.name}",
                    f"open-loop report of {spec.name} on every val row (seed {seed})",
                    _open_loop_stage(study, seed, spec),
                    11 * rc.val_episodes * 0.05 + 10,
                    needs=(f"train/seed{seed}/{spec.name}", "data/train", "data/val"),
                )
            )
        # the probes first (minutes), then the closed loop (the longest evaluation): a study cut short
        # has every policy's given-instruction numbers. The routing runs that are not evaluated
        # closed loop (the references) are probed too: their fixed-instruction behaviour is what the
        # full-update runs keep or lose.
        for spec in study.evaluated() + [s for s in study.analysed() if not s.evaluate]:
            stages.append(
                Stage(
                    f"probes/seed{seed}/{spec.name}",
                    f"fixed-instruction probes of {spec.name} (seed {seed})",
                    _probe_stage(study, seed, spec),
                    pr_cost,
                    needs=(f"train/seed{seed}/{spec.name}",),
                )
            )
        for spec in study.evaluated():
            stages.append(
                Stage(
                    f"closed_loop/seed{seed}/{spec.name}",
                    f"closed-loop evaluation of {spec.name} (seed {seed})",
                    _closed_loop_stage(study, seed, spec),
                    cl_cost,
                    needs=(f"train/seed{seed}/{spec.name}",),
                )
            )
        stages.append(Stage(f"compare/seed{seed}", f"comparison tables (seed {seed})", _compare_stage(study, seed), 5))
        stages.append(
            Stage(
                f"analysis/seed{seed}",
                f"mechanistic analysis (seed {seed})",
                _analysis_stage(study, seed),
                25.0 * len(study.analysed()) * (1 + rc.checkpoints) / 2,
            )
        )
    if rc.sweep.enabled:
        for seed in study.seeds:
            stages += _sweep_stages(study, seed, trained_from)
    stages.append(Stage("report", "write report.md and report.html", _report_stage(study), 15, refresh=True))
    return stages


def _sweep_stages(study: Study, seed: int, trained_from: tuple[str, ...]) -> list[Stage]:
    """The action-pressure sweep of ``seed`` (:mod:`aqf.reproduce.sweep`): one stage per cell, each
    after its interface's reference run (and, for a pressure cell, the reference cell whose token
    states it is compared with), then the table and plots."""
    from aqf.reproduce.sweep import sweep_cells

    sc = study.cfg.reproduce.sweep
    r_ref = study.policy_config(seed, study.reference_spec(INTERFACES[0])).train.policy.schedules.r_loss_weight.end
    out, keys = [], []
    for cell in sweep_cells(sc, INTERFACES, r_ref):
        key = f"sweep/seed{seed}/{cell.interface}/{cell.name}"
        ref_train = f"train/seed{seed}/{study.reference_spec(cell.interface).name}"
        needs = tuple(dict.fromkeys(trained_from + ("data/train", "data/val", ref_train)))
        if not cell.is_reference:
            needs += (f"sweep/seed{seed}/{cell.interface}/reference",)
        title = (
            f"sweep: {cell.interface} reference ({sc.steps} steps, seed {seed})"
            if cell.is_reference
            else f"sweep: {cell.interface} at r end {cell.r_end:g}, backbone lr x{cell.backbone_lr_scale:g} "
            f"({sc.steps} steps, seed {seed})"
        )
        out.append(Stage(key, title, _sweep_cell_stage(study, seed, cell), 0.6 * sc.steps + 60, needs=needs))
        keys.append(key)
    out.append(
        Stage(
            f"sweep/seed{seed}/table",
            f"the sweep's table and phase plots (seed {seed})",
            _sweep_table_stage(study, seed),
            10,
            needs=tuple(keys),
        )
    )
    return out


def _sweep_cell_stage(study: Study, seed: int, cell):
    def run() -> dict:
        from aqf.reproduce.sweep import run_cell

        rec = run_cell(study, seed, cell)
        return {
            "train_seconds": rec.get("train_seconds"),
            "ood_rate": rec["generation"]["ood_rate"],
            "direction_accuracy": rec["generation"]["direction_accuracy"],
        }

    return run


def _sweep_table_stage(study: Study, seed: int):
    def run() -> dict:
        from aqf.reproduce.sweep_report import write_sweep

        sc = study.cfg.reproduce.sweep
        res = write_sweep(
            study.sweep_dir(seed),
            {
                "seed": seed,
                "steps": sc.steps,
                "eval_rows": sc.eval_rows,
                "r_end": sc.r_end,
                "backbone_lr_scale": sc.backbone_lr_scale,
            },
        )
        return {k: v["statement"] for k, v in res["verdicts"].items()}

    return run


__all__ = ["RunSpec", "Study", "run_specs", "plan", "MAIN_ROUTING", "INTERFACES"]  # the study's names, re-exported
