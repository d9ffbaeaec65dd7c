"""Which stages a study has, and what each one runs (DESIGN data flow: sim -> data -> model ->
train -> eval -> analysis -> report).

Default study: data (train, val, shifted) -> VL pretraining of the backbone -> direct fusion and the
Action QFormer under ``full_update`` (evaluated) and under ``action_update_blocked`` (each
interface's reference for the mechanistic analysis) -> closed-loop evaluation on the four scenarios
in the shifted domain, generated and given instructions -> fixed-instruction probes -> analysis ->
report. ``reproduce.full`` adds the other two routing settings (analysed) and the four Action
QFormer ablations (evaluated). ``reproduce.seeds`` repeats training and evaluation per seed.

    study = Study.create("tiny", "runs/demo", overrides=[])
    run_stages(study.root, plan(study))
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from aqf.config import AQFConfig, load_config, to_dict
from aqf.errors import AQFError
from aqf.model.interfaces.registry import BUILT_IN_NAMES, all_ablations, interface_spec
from aqf.model.routing import PAPER_ROUTINGS, REFERENCE_ROUTING
from aqf.reproduce.stages import Stage
from aqf.tracking import check_installed

MAIN_ROUTING = "full_update"
INTERFACES = BUILT_IN_NAMES  # the paper compares its two interfaces; others run through `aqf train policy`


@dataclass(frozen=True)
class RunSpec:
    """One policy training of the study: ``name`` is its folder ("action_qformer-full_update",
    "action_qformer-ablation-query_only"); ``evaluate``: closed loop and probes; ``analyse``: part
    of the mechanistic analysis (routing runs only: an ablation is a different architecture)."""

    name: str
    interface: str
    routing: str
    ablation: str | None = None
    evaluate: bool = False
    analyse: bool = False

    @property
    def overrides(self) -> list[str]:
        out = [f"policy.interface={self.interface}", f"train.policy.routing={self.routing}"]
        return out + (list(all_ablations()[self.ablation]) if self.ablation else [])


def run_specs(full: bool) -> list[RunSpec]:
    routings = PAPER_ROUTINGS if full else (REFERENCE_ROUTING, MAIN_ROUTING)
    specs = [RunSpec(f"{i}-{r}", i, r, evaluate=r == MAIN_ROUTING, analyse=True) for i in INTERFACES for r in routings]
    if full:
        specs += [
            RunSpec(f"action_qformer-ablation-{a}", "action_qformer", MAIN_ROUTING, a, evaluate=True)
            for a in interface_spec("action_qformer").ablations
        ]
    # the two main runs first: a study cut short has its headline comparison before anything else
    return sorted(specs, key=lambda s: (s.routing != MAIN_ROUTING or s.ablation is not None, s.ablation or ""))


@dataclass
class Study:
    """A study folder and its resolved config (``cfg.reproduce`` holds the scale)."""

    root: Path
    preset: str
    overrides: list[str]
    cfg: AQFConfig
    specs: list[RunSpec] = field(default_factory=list)

    @classmethod
    def create(cls, preset: str, root: str | Path, overrides: list[str] | None = None) -> "Study":
        overrides = list(overrides or [])
        cfg = load_config(preset, overrides)
        return cls(Path(root), preset, overrides, cfg, run_specs(cfg.reproduce.full))

    @property
    def identity(self) -> dict:
        return {"preset": self.cfg.preset, "overrides": self.overrides, "config": to_dict(self.cfg)}

    @property
    def seeds(self) -> list[int]:
        return [self.cfg.seed + k for k in range(self.cfg.reproduce.seeds)]

    def data(self, split: str) -> Path:
        return self.root / "data" / split

    @property
    def backbone_source(self) -> str:
        if self.cfg.reproduce.backbone_steps == 0:
            return self.cfg.backbone.source
        return str((self.root / "backbone" / "backbone").resolve())

    def train_dir(self, seed: int, spec: RunSpec) -> Path:
        return self.root / f"seed{seed}" / "train" / spec.name

    def eval_dir(self, seed: int, spec: RunSpec) -> Path:
        return self.root / f"seed{seed}" / "eval" / spec.name

    def compare_dir(self, seed: int) -> Path:
        return self.root / f"seed{seed}" / "eval" / "compare"

    def analysis_dir(self, seed: int) -> Path:
        return self.root / f"seed{seed}" / "analysis"

    @property
    def policy_steps(self) -> int:
        rc = self.cfg.reproduce
        return rc.policy_steps or self.cfg.train.policy.steps

    def policy_config(self, seed: int, spec: RunSpec) -> AQFConfig:
        steps = self.policy_steps
        n_ck = self.cfg.reproduce.checkpoints
        extra = [
            f"seed={seed}",
            f"backbone.source={self.backbone_source}",
            f"train.policy.steps={steps}",
            f"train.policy.save_steps={max(1, steps // n_ck)}",
            f"train.policy.save_total_limit={n_ck}",
        ]
        return load_config(self.preset, self.overrides + spec.overrides + extra)

    def eval_overrides(self) -> list[str]:
        """The ``eval.*`` overrides of the study's scale (values left unset keep the preset's)."""
        rc = self.cfg.reproduce
        seeds = f"[{', '.join(str(s) for s in rc.probe_scene_seeds)}]" if rc.probe_scene_seeds else None
        pairs = (
            ("eval.closed_loop.episodes", rc.closed_loop_episodes),
            ("eval.closed_loop.max_control_steps", rc.max_control_steps),
            ("eval.probes.views", rc.probe_views),
            ("eval.probes.scene_seeds", seeds),
        )
        return [f"{k}={v}" for k, v in pairs if v]

    def evaluated(self) -> list[RunSpec]:
        return [s for s in self.specs if s.evaluate]

    def analysed(self) -> list[RunSpec]:
        return [s for s in self.specs if s.analyse]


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


def _backbone_stage(study: Study):
    def run() -> dict:
        from aqf.train.pretrain_backbone import pretrain_backbone

        m = pretrain_backbone(
            study.data("train"),
            study.root / "backbone",
            study.cfg,
            val=study.data("val"),
            shifted=study.data("shifted"),
            steps=study.cfg.reproduce.backbone_steps,
        )
        return {k: m[k] for k in ("steps", "train_loss", "train_seconds", "train_rows")} | {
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

        # the reference agents run once, beside the first evaluated policy of the first seed (same
        # episodes for every policy); the tables take them from there
        first = seed == study.seeds[0] and spec == study.evaluated()[0]
        res = evaluate_closed_loop(
            str(study.train_dir(seed, spec) / "policy"),
            study.eval_dir(seed, spec),
            overrides=study.eval_overrides() + [f"eval.closed_loop.baselines={str(first).lower()}"],
        )
        return {"timing": res.get("timing"), "episodes_per_scenario": res.get("episodes_per_scenario")}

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

        compare_runs([str(study.eval_dir(seed, s)) for s in study.evaluated()], study.compare_dir(seed))
        return {}

    return run


def _analysis_stage(study: Study, seed: int):
    def run() -> dict:
        from aqf.analysis.analyze import analyze

        res = analyze(
            [study.train_dir(seed, s) for s in study.analysed()],
            study.data(study.cfg.reproduce.analysis_split),
            study.analysis_dir(seed),
            study.cfg,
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
            0.5 * n + 3,
        )
        for split, n in (("train", rc.train_episodes), ("val", rc.val_episodes), ("shifted", rc.shifted_episodes))
    ]
    if rc.backbone_steps != 0:
        steps = rc.backbone_steps or cfg.train.backbone.steps
        stages.append(
            Stage("backbone", f"VL-pretrain the backbone ({steps} steps)", _backbone_stage(study), 0.25 * steps + 20)
        )
    ev = study.eval_overrides()
    probe_cfg = load_config(study.preset, study.overrides + ev).eval
    cl = probe_cfg.closed_loop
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
                )
            )
        for spec in study.evaluated():
            stages.append(
                Stage(
                    f"closed_loop/seed{seed}/{spec.name}",
                    f"closed-loop evaluation of {spec.name} (seed {seed})",
                    _closed_loop_stage(study, seed, spec),
                    cl_cost,
                )
            )
            stages.append(
                Stage(
                    f"probes/seed{seed}/{spec.name}",
                    f"fixed-instruction probes of {spec.name} (seed {seed})",
                    _probe_stage(study, seed, spec),
                    pr_cost,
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
    stages.append(Stage("report", "write report.md and report.html", _report_stage(study), 15))
    return stages


__all__ = ["RunSpec", "Study", "run_specs", "plan", "MAIN_ROUTING", "INTERFACES"]
