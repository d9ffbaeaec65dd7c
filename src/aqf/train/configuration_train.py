"""Config dataclasses of the training stages (``aqf.train``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from aqf.errors import ConfigError


@dataclass
class PretrainConfig:
    """``aqf train backbone`` settings (``train.backbone`` in the config)."""

    steps: int = 6000                  # measured: 1500 steps stay at the majority answer, 6000 do not
    batch_size: int = 8
    lr: float = 1e-3
    vision_lr_scale: float = 0.1      # the vision tower's rate relative to lr (measured: 1.0 barely learns)
    warmup_ratio: float = 0.05
    weight_decay: float = 0.01
    max_grad_norm: float = 1.0
    save_steps: int = 500
    logging_steps: int = 25
    eval_rows: int = 400               # held-out rows per domain for the accuracy / OOD report
    val_fraction: float = 0.1          # of --data episodes held out when no --val is given
    format_weight: float = 0.0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "save_steps", "logging_steps", "eval_rows"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.backbone.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.vision_lr_scale <= 10:
            raise ConfigError(f"train.backbone.vision_lr_scale must be in (0, 10], got {self.vision_lr_scale}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"train.backbone.lr must be in (0, 1), got {self.lr}")
        if not 0 <= self.val_fraction < 0.9:
            raise ConfigError(f"train.backbone.val_fraction must be in [0, 0.9), got {self.val_fraction}")



@dataclass
class TrainConfig:
    backbone: PretrainConfig = field(default_factory=PretrainConfig)
