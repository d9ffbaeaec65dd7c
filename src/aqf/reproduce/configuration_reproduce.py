"""Config of ``aqf reproduce`` (``reproduce`` in a preset): the scale of the study.

A value left ``None`` takes the stage's own config (``train.backbone.steps``,
``train.policy.steps``, ``eval.closed_loop.episodes`` ...), so a preset that sets only the stage
configs runs them at that scale; ``tiny`` sets small values here to fit its time budget.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from aqf.errors import require as _check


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
        _check(
            self.analysis_split in ("train", "val", "shifted"),
            f"reproduce.analysis_split must be train, val or shifted, got '{self.analysis_split}'",
        )
