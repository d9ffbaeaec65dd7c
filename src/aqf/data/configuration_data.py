"""Config dataclasses of the data stage (``aqf.data``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from aqf.data.semantics import MotionThresholds
from aqf.errors import require as _check


@dataclass
class SamplingConfig:
    """Which timestamps of which trajectories become samples.

    Clean samples are taken every ``sample_every_s`` along the expert rollout (plus its final pose,
    the ``stop`` sample). Recovery samples: from a clean pose, ``perturb_s`` seconds of random
    commands (speed up to the robot's maximum, turn rate up to ``perturb_turn_deg_s``) are executed
    with collision checking, then the expert replans from where the robot ended up; its corrective
    chunk is the label. ``recovery_ratio`` is the target share of recovery samples.
    """

    horizon: int = 8
    sample_every_s: float = 1.0
    recovery_ratio: float = 0.3
    perturb_s: float = 1.0
    perturb_turn_deg_s: float = 75.0
    max_episode_s: float = 120.0

    def __post_init__(self) -> None:
        _check(1 <= self.horizon <= 64, f"horizon must be in [1, 64], got {self.horizon}")
        _check(0.05 <= self.sample_every_s <= 30.0, f"sample_every_s must be in [0.05, 30], got {self.sample_every_s}")
        _check(0.0 <= self.recovery_ratio < 1.0, f"recovery_ratio must be in [0, 1), got {self.recovery_ratio}")
        _check(0.05 <= self.perturb_s <= 10.0, f"perturb_s must be in [0.05, 10], got {self.perturb_s}")
        _check(0.0 <= self.perturb_turn_deg_s <= 720.0,
               f"perturb_turn_deg_s must be in [0, 720], got {self.perturb_turn_deg_s}")
        _check(self.max_episode_s > 0, f"max_episode_s must be > 0, got {self.max_episode_s}")


@dataclass
class LabelerConfig:
    """Instruction labeler. ``kind: rule`` is the offline default; ``openai`` posts to an
    OpenAI-compatible chat-completions endpoint and falls back to the rules when the reply does not
    parse or the call fails."""

    kind: Literal["rule", "openai"] = "rule"
    object_prob: float = 0.75         # chance of an object template when one applies
    near_field_m: float = 3.5         # landmarks farther than this are not named
    min_pixel_frac: float = 0.004     # of the frame, for an object to count as visible
    segmentation_downscale: int = 2   # visibility is read from a segmentation this many times smaller
    detail_prob: float = 0.25         # chance of an optional colour / qualifier on an unambiguous target
    endpoint: str = ""                # e.g. http://127.0.0.1:8000/v1
    model: str = ""
    api_key_env: str = "OPENAI_API_KEY"
    timeout_s: float = 30.0

    def __post_init__(self) -> None:
        for name in ("object_prob", "min_pixel_frac", "detail_prob"):
            v = getattr(self, name)
            _check(0.0 <= v <= 1.0, f"{name} must be in [0, 1], got {v}")
        _check(1 <= self.segmentation_downscale <= 8,
               f"segmentation_downscale must be in [1, 8], got {self.segmentation_downscale}")
        _check(0.0 < self.near_field_m <= 20.0, f"near_field_m must be in (0, 20], got {self.near_field_m}")
        _check(self.timeout_s > 0, f"timeout_s must be > 0, got {self.timeout_s}")
        if self.kind == "openai":
            _check(bool(self.endpoint), "labeler.kind=openai needs labeler.endpoint (an OpenAI-compatible base URL)")
            _check(bool(self.model), "labeler.kind=openai needs labeler.model")


@dataclass
class DatasetConfig:
    """On-disk layout of generated datasets."""

    episodes_per_shard: int = 8
    image_format: Literal["png", "jpeg"] = "png"
    jpeg_quality: int = 95
    max_template_share: float = 0.3   # templates above this share of a shard are subsampled down to it
    workers: int = 2

    def __post_init__(self) -> None:
        _check(1 <= self.episodes_per_shard <= 10_000,
               f"episodes_per_shard must be in [1, 10000], got {self.episodes_per_shard}")
        _check(50 <= self.jpeg_quality <= 100, f"jpeg_quality must be in [50, 100], got {self.jpeg_quality}")
        _check(0.05 <= self.max_template_share <= 1.0,
               f"max_template_share must be in [0.05, 1], got {self.max_template_share}")
        _check(1 <= self.workers <= 256, f"workers must be in [1, 256], got {self.workers}")


@dataclass
class DataConfig:
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    labeler: LabelerConfig = field(default_factory=LabelerConfig)
    motion: MotionThresholds = field(default_factory=MotionThresholds)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
