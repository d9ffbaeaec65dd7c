"""A study: its folder, its resolved config and the policy runs it trains (``RunSpec``); the
stages that run it are in :mod:`aqf.reproduce.pipeline`, the report in :mod:`aqf.reproduce.report`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from aqf.config import AQFConfig, load_config
from aqf.errors import AQFError
from aqf.model.interfaces.registry import BUILT_IN_NAMES, all_ablations, interface_spec
from aqf.model.routing import PAPER_ROUTINGS, REFERENCE_ROUTING
from aqf.typed_config import to_dict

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
    visual_source: str | None = None  # None: the interface's configured one

    @property
    def overrides(self) -> list[str]:
        out = [f"policy.interface={self.interface}", f"train.policy.routing={self.routing}"]
        if self.visual_source is not None:
            out.append(f"policy.{self.interface}.visual_source={self.visual_source}")
        return out + (list(all_ablations()[self.ablation]) if self.ablation else [])


def run_specs(
    full: bool, extra_direct_fusion_sources: tuple[str, ...] = (), direct_fusion_source: str = ""
) -> list[RunSpec]:
    """The study's policy runs: both interfaces under the reference and the main routing (every
    routing with ``full``, plus the Action QFormer ablations), and one more evaluated direct-fusion
    ``full_update`` run per entry of ``extra_direct_fusion_sources`` other than
    ``direct_fusion_source`` (the configured one); those have no reference of their own, so the
    mechanism analysis leaves them out."""
    routings = PAPER_ROUTINGS if full else (REFERENCE_ROUTING, MAIN_ROUTING)
    specs = [RunSpec(f"{i}-{r}", i, r, evaluate=r == MAIN_ROUTING, analyse=True) for i in INTERFACES for r in routings]
    specs += [
        RunSpec(f"direct_fusion-{MAIN_ROUTING}-{v}", "direct_fusion", MAIN_ROUTING, evaluate=True, visual_source=v)
        for v in extra_direct_fusion_sources
        if v != direct_fusion_source
    ]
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
        specs = run_specs(
            cfg.reproduce.full,
            tuple(cfg.reproduce.extra_direct_fusion_sources),
            cfg.policy.direct_fusion.visual_source,
        )
        return cls(Path(root), preset, overrides, cfg, specs)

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

    def baselines_dir(self) -> Path:
        """The closed-loop reference agents' evaluation folder (one per study: no policy, the same
        episodes as every policy's closed loop)."""
        return self.root / "baselines"

    def baseline_runs(self) -> list[Path]:
        """``[baselines_dir()]`` once that stage has written its evaluation folder, else ``[]`` (a
        study made before the agents had their own stage keeps them in its first policy's folder)."""
        d = self.baselines_dir()
        return [d] if (d / "eval.json").is_file() else []

    def compare_dir(self, seed: int) -> Path:
        return self.root / f"seed{seed}" / "eval" / "compare"

    def analysis_dir(self, seed: int) -> Path:
        return self.root / f"seed{seed}" / "analysis"

    @property
    def policy_steps(self) -> int:
        rc = self.cfg.reproduce
        return rc.policy_steps or self.cfg.train.policy.steps

    def policy_overrides(self, seed: int, spec: RunSpec) -> list[str]:
        """The overrides of the preset that make ``spec``'s policy config at ``seed``."""
        steps = self.policy_steps
        n_ck = self.cfg.reproduce.checkpoints
        extra = [
            f"seed={seed}",
            f"backbone.source={self.backbone_source}",
            f"train.policy.steps={steps}",
            f"train.policy.save_steps={max(1, steps // n_ck)}",
            f"train.policy.save_total_limit={n_ck}",
        ]
        return self.overrides + spec.overrides + extra

    def policy_config(self, seed: int, spec: RunSpec) -> AQFConfig:
        return load_config(self.preset, self.policy_overrides(seed, spec))

    def reference_spec(self, interface: str) -> RunSpec:
        """``interface``'s ``action_update_blocked`` run (the mechanism's and the sweep's reference)."""
        for s in self.specs:
            if s.interface == interface and s.routing == REFERENCE_ROUTING and s.ablation is None:
                return s
        raise AQFError(f"the study has no {REFERENCE_ROUTING} run of {interface}")

    def sweep_dir(self, seed: int) -> Path:
        """The action-pressure sweep's cells of ``seed`` (interface / cell), its table and plots."""
        return self.root / f"seed{seed}" / "sweep"

    def backbone_config(self) -> AQFConfig:
        """The config of the backbone stage: the study's, with the vision phase at the study's
        scale (``reproduce.vision_steps``; unset keeps ``train.vision.steps``)."""
        steps = self.cfg.reproduce.vision_steps
        if steps is None or steps == self.cfg.train.vision.steps:
            return self.cfg
        return load_config(self.preset, self.overrides + [f"train.vision.steps={steps}"])

    def eval_overrides(self) -> list[str]:
        """The ``eval.*`` overrides of the study: its own and those of its scale (values left unset
        keep the preset's)."""
        rc = self.cfg.reproduce
        seeds = f"[{', '.join(str(s) for s in rc.probe_scene_seeds)}]" if rc.probe_scene_seeds else None
        pairs = (
            ("eval.closed_loop.episodes", rc.closed_loop_episodes),
            ("eval.closed_loop.max_control_steps", rc.max_control_steps),
            ("eval.probes.views", rc.probe_views),
            ("eval.probes.scene_seeds", seeds),
        )
        # the study's own eval.* overrides first (a policy folder keeps no evaluation settings)
        return [o for o in self.overrides if o.startswith("eval.")] + [f"{k}={v}" for k, v in pairs if v]

    def evaluated(self) -> list[RunSpec]:
        return [s for s in self.specs if s.evaluate]

    def analysed(self) -> list[RunSpec]:
        return [s for s in self.specs if s.analyse]


__all__ = ["RunSpec", "Study", "run_specs", "MAIN_ROUTING", "INTERFACES"]
