"""Config dataclasses of the data stage (``aqf.data``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from aqf.data.chunks import DEFAULT_HORIZON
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

    # chunk steps H: not set here but derived from ``policy.head.horizon`` (AQFConfig), so the data a
    # policy trains on always has the length its head predicts
    horizon: int = field(default=DEFAULT_HORIZON, init=False)
    sample_every_s: float = 1.0
    recovery_ratio: float = 0.3
    perturb_s: float = 1.0
    perturb_turn_deg_s: float = 75.0
    max_episode_s: float = 120.0

    def __post_init__(self) -> None:
        _check(0.05 <= self.sample_every_s <= 30.0, f"sample_every_s must be in [0.05, 30], got {self.sample_every_s}")
        _check(0.0 <= self.recovery_ratio < 1.0, f"recovery_ratio must be in [0, 1), got {self.recovery_ratio}")
        _check(0.05 <= self.perturb_s <= 10.0, f"perturb_s must be in [0.05, 10], got {self.perturb_s}")
        _check(
            0.0 <= self.perturb_turn_deg_s <= 720.0,
            f"perturb_turn_deg_s must be in [0, 720], got {self.perturb_turn_deg_s}",
        )
        _check(self.max_episode_s > 0, f"max_episode_s must be > 0, got {self.max_episode_s}")


# Bumped whenever the labeling rules change what a row's instruction is; recorded in every dataset's
# manifest, so that a run configured for one labeling refuses data made with another.
LABELING_VERSION = 2

# The scenario generators a split's episodes are drawn from (``aqf.sim.scenarios``).
EPISODE_SCENARIOS = (
    "fridge_far_target",
    "door_obstacle",
    "chair_turn_around",
    "table_sharp_turn",
    "fridge_far_target_long",
    "chair_turn_around_long",
    "table_sharp_turn_long",
    "objectnav",
)


def _default_mix() -> dict[str, float]:
    return {"fridge_far_target": 1.0, "door_obstacle": 1.0, "chair_turn_around": 1.0, "table_sharp_turn": 1.0}


@dataclass
class EpisodeMixConfig:
    """Where a split's episodes come from: the share of each scenario generator (weights, normalised)
    and whether its goal category is drawn from the scene (``any_category``) or is the scenario's own.

    The default draws training episodes like the four short closed-loop scenarios, for every
    category, so that the frame explains most labels; ``{objectnav: 1}`` gives the long ObjectNav
    episodes of earlier releases."""

    scenarios: dict[str, float] = field(default_factory=_default_mix)
    any_category: bool = True

    def __post_init__(self) -> None:
        _check(
            isinstance(self.scenarios, dict) and len(self.scenarios) >= 1,
            "data.episodes.scenarios must map at least one scenario to a weight",
        )
        for name, w in self.scenarios.items():
            _check(
                name in EPISODE_SCENARIOS,
                f"data.episodes.scenarios: unknown scenario '{name}' (choose from {', '.join(EPISODE_SCENARIOS)})",
            )
            _check(
                isinstance(w, (int, float)) and w >= 0,
                f"data.episodes.scenarios.{name} must be a weight >= 0, got {w!r}",
            )
        _check(sum(self.scenarios.values()) > 0, "data.episodes.scenarios: the weights must not all be 0")

    def counts(self, n: int) -> dict[str, int]:
        """Episodes per scenario for a split of ``n`` (largest remainder, in the mapping's order)."""
        names = [k for k, w in self.scenarios.items() if w > 0]
        w = np.array([self.scenarios[k] for k in names], dtype=np.float64)
        exact = n * w / w.sum()
        base = np.floor(exact).astype(int)
        for i in np.argsort(-(exact - base), kind="stable")[: n - int(base.sum())]:
            base[i] += 1
        return {k: int(c) for k, c in zip(names, base)}


@dataclass
class LabelerConfig:
    """Instruction labeler. ``kind: rule`` is the offline default; ``openai`` posts to an
    OpenAI-compatible chat-completions endpoint and falls back to the rules when the reply does not
    parse or the call fails."""

    kind: Literal["rule", "openai"] = "rule"
    object_prob: float = 0.75  # chance of an object template when one applies
    near_field_m: float = 3.5  # landmarks farther than this are not named
    min_pixel_frac: float = 0.004  # of the frame, for an object to count as visible
    segmentation_downscale: int = 2  # visibility is read from a segmentation this many times smaller
    detail_prob: float = 0.25  # chance of an optional colour / qualifier on an unambiguous target
    # Of those optional details, the share that names the target's side ("on your left", "ahead")
    # rather than its colour (a target without a colour always gets the side). With ``detail_prob``
    # 1 and this 1, every object instruction says where its target is, so a policy can follow the
    # words alone, and a backbone that generates them has to read the side off the frame.
    detail_side_prob: float = 0.5
    # What the instruction describes: the first ``horizon_steps`` steps of the action chunk (null =
    # the whole chunk). Measured on a 32-episode val split: a perception-only rule beats the majority
    # direction by 34 points with the whole chunk, 33 with 6 steps, 21 with 4 and 12 with 2 (README).
    horizon_steps: int | None = None
    # When the goal itself is visible in the near field and the path approaches it, say so
    # ("move towards the fridge") with this probability instead of ``object_prob``.
    goal_object_prob: float = 1.0
    # The goal may be named up to this far (null: ``near_field_m``, as other landmarks): a distant but
    # visible target explains the motion towards it ("move towards the fridge").
    goal_near_field_m: float | None = 8.0
    # One surface form per template ("turn left", never "take a left"): for small presets whose
    # backbone cannot afford the lexical variety; every form still parses under the same grammar.
    canonical: bool = False
    endpoint: str = ""  # e.g. http://127.0.0.1:8000/v1
    model: str = ""
    api_key_env: str = "OPENAI_API_KEY"
    timeout_s: float = 30.0

    def __post_init__(self) -> None:
        _check(
            self.horizon_steps is None or 1 <= self.horizon_steps <= 64,
            f"data.labeler.horizon_steps must be in [1, 64] or null, got {self.horizon_steps}",
        )
        for name in ("object_prob", "min_pixel_frac", "detail_prob", "detail_side_prob", "goal_object_prob"):
            v = getattr(self, name)
            _check(0.0 <= v <= 1.0, f"{name} must be in [0, 1], got {v}")
        _check(
            1 <= self.segmentation_downscale <= 8,
            f"segmentation_downscale must be in [1, 8], got {self.segmentation_downscale}",
        )
        _check(0.0 < self.near_field_m <= 20.0, f"near_field_m must be in (0, 20], got {self.near_field_m}")
        _check(
            self.goal_near_field_m is None or 0.0 < self.goal_near_field_m <= 20.0,
            f"goal_near_field_m must be in (0, 20] or null, got {self.goal_near_field_m}",
        )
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
    max_template_share: float = 0.3  # templates above this share of a shard are subsampled down to it
    workers: int = 2
    max_abs_action: float = 10.0  # metres: a row whose action chunk leaves [-x, x] is refused at load

    def __post_init__(self) -> None:
        _check(0.0 < self.max_abs_action <= 1e4, f"max_abs_action must be in (0, 1e4], got {self.max_abs_action}")
        _check(
            1 <= self.episodes_per_shard <= 10_000,
            f"episodes_per_shard must be in [1, 10000], got {self.episodes_per_shard}",
        )
        _check(50 <= self.jpeg_quality <= 100, f"jpeg_quality must be in [50, 100], got {self.jpeg_quality}")
        _check(
            0.05 <= self.max_template_share <= 1.0,
            f"max_template_share must be in [0.05, 1], got {self.max_template_share}",
        )
        _check(1 <= self.workers <= 256, f"workers must be in [1, 256], got {self.workers}")


@dataclass
class DataConfig:
    episodes: EpisodeMixConfig = field(default_factory=EpisodeMixConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    labeler: LabelerConfig = field(default_factory=LabelerConfig)
    motion: MotionThresholds = field(default_factory=MotionThresholds)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
