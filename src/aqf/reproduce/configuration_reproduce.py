"""Config of ``aqf reproduce`` (``reproduce`` in a preset): the scale of the study.

A value left ``None`` takes the stage's own config (``train.backbone.steps``,
``train.policy.steps``, ``eval.closed_loop.episodes`` ...), so a preset that sets only the stage
configs runs them at that scale; ``tiny`` sets small values here to fit its time budget.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from aqf.errors import require as _check


@dataclass
class PressureSweepConfig:
    """The action-pressure sweep of a study (``reproduce.sweep``; :mod:`aqf.reproduce.sweep`).

    Every cell starts from its interface's ``action_update_blocked`` run (the warm start: a trained
    interface and head on the untouched backbone) and trains ``steps`` more under ``full_update``
    with the r schedule ending at one of ``r_end`` and the backbone's learning rate at one of
    ``backbone_lr_scale`` times the policy rate; each interface's reference cell trains the same
    steps from the same start under ``action_update_blocked``. ``eval_rows``: held-out val rows of
    each cell's open-loop measures (generation, direction, separation)."""

    enabled: bool = True
    r_end: list[float] = field(default_factory=lambda: [0.2, 0.05, 0.0])
    backbone_lr_scale: list[float] = field(default_factory=lambda: [1.0, 3.0, 10.0])
    steps: int = 200
    eval_rows: int = 256

    def __post_init__(self) -> None:
        _check(self.steps >= 1, f"reproduce.sweep.steps must be >= 1, got {self.steps}")
        _check(self.eval_rows >= 16, f"reproduce.sweep.eval_rows must be >= 16, got {self.eval_rows}")
        _check(len(self.r_end) >= 1, "reproduce.sweep.r_end must hold at least one value")
        _check(len(self.backbone_lr_scale) >= 1, "reproduce.sweep.backbone_lr_scale must hold at least one value")
        for name in ("r_end", "backbone_lr_scale"):
            vals = getattr(self, name)
            _check(len(set(vals)) == len(vals), f"reproduce.sweep.{name} repeats a value: {vals}")
        for r in self.r_end:
            _check(0.0 <= r <= 1.0, f"reproduce.sweep.r_end values must be in [0, 1], got {r}")
        for x in self.backbone_lr_scale:
            _check(0.0 < x <= 100.0, f"reproduce.sweep.backbone_lr_scale values must be in (0, 100], got {x}")


@dataclass
class ReproduceConfig:
    """``train_episodes`` / ``val_episodes`` / ``shifted_episodes``: episodes of the three data
    splits. ``backbone_steps``: VL pretraining steps of the in-project backbone; 0 skips the stage
    and uses ``backbone.source`` as it is (the paper preset's local Qwen2.5-VL-3B).
    ``vision_steps``: steps of the tiny vision tower's dense pretraining, the backbone stage's
    phase 1 (``train.vision``; 0: none). ``checkpoints``:
    saved checkpoints per policy run (the analysis' over-training curve; also where a killed run
    resumes). ``seeds``: training/evaluation repeats (seed ``cfg.seed + k``); data and backbone are
    shared. ``full``: add every routing setting and the Action QFormer ablations.
    ``extra_direct_fusion_sources``: visual sources besides ``policy.direct_fusion.visual_source``
    for which the study trains and evaluates one more direct-fusion ``full_update`` run each.
    ``sweep``: the action-pressure sweep (:class:`PressureSweepConfig`).
    ``analysis_split``: the data split the mechanistic analysis reads."""

    train_episodes: int = 84
    val_episodes: int = 8
    shifted_episodes: int = 24
    backbone_steps: int | None = None
    vision_steps: int | None = None
    policy_steps: int | None = None
    checkpoints: int = 2
    seeds: int = 1
    full: bool = False  # all routing settings and the four AQF ablations (`--full`)
    closed_loop_episodes: int | None = None
    max_control_steps: int | None = None
    probe_views: int | None = None
    probe_scene_seeds: list[int] | None = None
    analysis_split: str = "shifted"
    report_figures: int = 2  # rollout / overlay figures per kind in the report
    notes: list[str] = field(default_factory=list)  # stated in the report's setup section
    extra_direct_fusion_sources: list[str] = field(default_factory=lambda: ["vision_encoder"])
    sweep: PressureSweepConfig = field(default_factory=PressureSweepConfig)

    def __post_init__(self) -> None:
        for name in ("train_episodes", "val_episodes", "shifted_episodes", "checkpoints", "seeds", "report_figures"):
            _check(getattr(self, name) >= 1, f"reproduce.{name} must be >= 1, got {getattr(self, name)}")
        _check(
            self.backbone_steps is None or self.backbone_steps >= 0,
            f"reproduce.backbone_steps must be >= 0, got {self.backbone_steps}",
        )
        _check(
            self.vision_steps is None or self.vision_steps >= 0,
            f"reproduce.vision_steps must be >= 0, got {self.vision_steps}",
        )
        for name in ("policy_steps", "closed_loop_episodes", "max_control_steps", "probe_views"):
            v = getattr(self, name)
            _check(v is None or v >= 1, f"reproduce.{name} must be >= 1, got {v}")
        _check(
            self.probe_scene_seeds is None or len(self.probe_scene_seeds) >= 1,
            "reproduce.probe_scene_seeds must hold at least one seed",
        )
        from aqf.model.interfaces.configuration_interfaces import VISUAL_SOURCES

        srcs = self.extra_direct_fusion_sources
        _check(len(set(srcs)) == len(srcs), f"reproduce.extra_direct_fusion_sources repeats a source: {srcs}")
        for v in srcs:
            _check(
                v in VISUAL_SOURCES,
                f"unknown reproduce.extra_direct_fusion_sources entry '{v}' (choose from {', '.join(VISUAL_SOURCES)})",
            )
        _check(
            self.analysis_split in ("train", "val", "shifted"),
            f"reproduce.analysis_split must be train, val or shifted, got '{self.analysis_split}'",
        )
