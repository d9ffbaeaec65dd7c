"""Loss-side schedules (paper Supplement A.5 "Loss Weight Scheduling"): a value as a function of the
optimisation step, ``p = min(step / total_steps, 1)``:

* ``constant``: ``start``
* ``linear``:   ``start + (end - start) p``
* ``cosine``:   ``end + (start - end) (1 + cos(pi p)) / 2``
* ``sigmoid``:  ``start + (end - start) (s(k (p - 1/2)) - s(-k/2)) / (s(k/2) - s(-k/2))``, s the
  logistic function and k = ``steepness`` (rescaled so that it starts at ``start`` and ends at ``end``)

Every kind moves monotonically from ``start`` to ``end``, so a value stays inside its bounds when
both ends do. ``total_steps`` defaults to the run's number of optimisation steps.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from aqf.errors import ConfigError

SCHEDULE_KINDS: tuple[str, ...] = ("constant", "linear", "cosine", "sigmoid")


@dataclass
class ScheduleConfig:
    kind: str = "constant"
    start: float = 0.0
    end: float | None = None  # None: same as start
    total_steps: int | None = None  # None: the run's max steps
    steepness: float = 10.0  # sigmoid only

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULE_KINDS:
            raise ConfigError(f"unknown schedule kind '{self.kind}' (choose from {', '.join(SCHEDULE_KINDS)})")
        if self.total_steps is not None and self.total_steps < 1:
            raise ConfigError(f"schedule total_steps must be >= 1, got {self.total_steps}")
        if not self.steepness > 0:
            raise ConfigError(f"schedule steepness must be > 0, got {self.steepness}")
        for v in (self.start, self.end):
            if v is not None and not math.isfinite(v):
                raise ConfigError(f"schedule values must be finite, got {v}")

    @property
    def stop(self) -> float:
        return self.start if self.end is None else float(self.end)

    def value(self, step: int, total_steps: int | None = None) -> float:
        total = self.total_steps or total_steps
        if self.kind == "constant" or not total:
            return float(self.start)
        p = min(max(step / total, 0.0), 1.0)
        a, b = float(self.start), self.stop
        if self.kind == "linear":
            return a + (b - a) * p
        if self.kind == "cosine":
            return b + (a - b) * 0.5 * (1.0 + math.cos(math.pi * p))
        k = self.steepness
        sig = lambda x: 1.0 / (1.0 + math.exp(-x))  # noqa: E731
        lo, hi = sig(-k / 2), sig(k / 2)
        return a + (b - a) * (sig(k * (p - 0.5)) - lo) / (hi - lo)


# What each scheduled value is allowed to be (checked at both ends of its schedule).
BOUNDS: dict[str, tuple[float, float]] = {
    "r_loss_weight": (0.0, 1.0),
    "format_weight": (0.0, math.inf),
    "start_weight": (0.0, math.inf),
    "end_weight": (0.0, math.inf),
    "margin_weight": (0.0, math.inf),
    "margin": (0.0, math.inf),
}


@dataclass
class LossSchedules:
    """The values the schedule callback sets on the model every step: the language-loss weight r
    (``r_loss_weight``) and the language-side terms of :class:`~aqf.model.losses.LanguageLossWeights`."""

    r_loss_weight: ScheduleConfig = field(default_factory=lambda: ScheduleConfig("constant", 0.5))
    format_weight: ScheduleConfig = field(default_factory=lambda: ScheduleConfig("constant", 0.0))
    start_weight: ScheduleConfig = field(default_factory=lambda: ScheduleConfig("constant", 1.0))
    end_weight: ScheduleConfig = field(default_factory=lambda: ScheduleConfig("constant", 1.0))
    margin_weight: ScheduleConfig = field(default_factory=lambda: ScheduleConfig("constant", 0.0))
    margin: ScheduleConfig = field(default_factory=lambda: ScheduleConfig("constant", 1.0))

    def __post_init__(self) -> None:
        for name, (lo, hi) in BOUNDS.items():
            s = getattr(self, name)
            for end, v in (("start", s.start), ("end", s.stop)):
                if not lo <= v <= hi:
                    raise ConfigError(f"schedule {name}.{end} = {v} leaves [{lo:g}, {hi:g}]")

    def values(self, step: int, total_steps: int | None = None) -> dict[str, float]:
        return {name: getattr(self, name).value(step, total_steps) for name in BOUNDS}

    def to_dict(self) -> dict:
        return asdict(self)
