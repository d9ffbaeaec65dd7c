"""Config dataclasses of the training stages (``aqf.train``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from aqf.errors import ConfigError
from aqf.train.schedules import LossSchedules


@dataclass
class PretrainConfig:
    """``aqf train backbone`` settings (``train.backbone`` in the config)."""

    steps: int = 6000  # measured: 1500 steps stay at the majority answer, 6000 do not
    batch_size: int = 8
    lr: float = 1e-3
    # the vision tower's rate relative to lr (measured: 1.0 barely learns); 0 freezes the tower (no
    # gradient reaches it, so the step skips its backward)
    vision_lr_scale: float = 0.1
    warmup_ratio: float = 0.05
    weight_decay: float = 0.01
    max_grad_norm: float = 1.0
    save_steps: int = 500
    logging_steps: int = 25
    eval_rows: int = 400  # held-out rows per domain for the accuracy / OOD report
    val_fraction: float = 0.1  # of --data episodes held out when no --val is given
    format_weight: float = 0.0
    # copies of the instruction-generation example per row (caption and grounding get one each)
    instruction_repeats: int = 1
    # with the tower frozen (vision_lr_scale 0): megabytes of per-frame tower features kept so that a
    # frame seen again skips the tower's forward (aqf.model.frozen_tower; speed only, 0 turns it off)
    frozen_tower_cache_mb: float = 1024.0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "save_steps", "logging_steps", "eval_rows", "instruction_repeats"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.backbone.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.frozen_tower_cache_mb <= 2**20:
            raise ConfigError(
                f"train.backbone.frozen_tower_cache_mb must be in [0, 1048576], got {self.frozen_tower_cache_mb}"
            )
        if not 0 <= self.vision_lr_scale <= 10:
            raise ConfigError(
                f"train.backbone.vision_lr_scale must be in [0, 10] (0 freezes the tower), got {self.vision_lr_scale}"
            )
        if not 0 < self.lr < 1:
            raise ConfigError(f"train.backbone.lr must be in (0, 1), got {self.lr}")
        if not 0 <= self.val_fraction < 0.9:
            raise ConfigError(f"train.backbone.val_fraction must be in [0, 0.9), got {self.val_fraction}")


VISION_TARGETS: tuple[str, ...] = ("presence", "coverage")


@dataclass
class VisionPretrainConfig:
    """``aqf train vision`` settings (``train.vision``): dense pretraining of the tiny backbone's
    vision tower on rendered frames (:mod:`aqf.train.pretrain_vision`) before its VL pretraining.

    ``steps`` 0 skips the stage (a loaded Qwen2.5-VL brings its own pretrained tower). Frames:
    ``scenes`` x ``views_per_scene`` train-domain frames to learn from, ``eval_scenes`` x
    ``views_per_scene`` frames of other scenes (and of the shifted domain) to score on. Targets:
    per visual token, whether each category covers at least ``min_coverage`` of it (binary
    cross-entropy, positives weighted ``pos_weight``, since most tokens show walls and floor).
    ``position_weight`` > 0 adds, with that weight, a cross-entropy for each token's own column and
    row on the merged-token grid, so the tokens carry where they are in their features (the
    language model reads positions otherwise only through M-RoPE's attention patterns).
    ``target``: ``presence`` (the label above) or ``coverage`` (the share of the token each
    category covers, a soft target of the same cross-entropy), so a token can also say how much of
    its cell an object fills (docs/results/tower-tokens).
    ``domains``: the visual domains whose frames the tower learns from, the ``scenes`` split evenly
    among them; ``randomized`` adds broad appearance (many textures, colours, lights) in the training
    domain's layouts and object instances, as a real encoder's pretraining images would
    (docs/results/tower-shift). ``shifted`` is refused: it is the held-out test look.
    """

    steps: int = 0
    scenes: int = 300
    views_per_scene: int = 40
    eval_scenes: int = 40
    batch_size: int = 32
    lr: float = 1e-3
    warmup_ratio: float = 0.05
    weight_decay: float = 0.01
    max_grad_norm: float = 1.0
    min_coverage: float = 0.1
    pos_weight: float = 3.0
    position_weight: float = 0.0
    target: str = "presence"
    domains: list[str] = field(default_factory=lambda: ["train"])
    save_steps: int = 500
    logging_steps: int = 50

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ConfigError(f"train.vision.steps must be >= 0 (0 skips the stage), got {self.steps}")
        for name in ("scenes", "views_per_scene", "eval_scenes", "batch_size", "save_steps", "logging_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.vision.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"train.vision.lr must be in (0, 1), got {self.lr}")
        if not 0 < self.min_coverage <= 1:
            raise ConfigError(f"train.vision.min_coverage must be in (0, 1], got {self.min_coverage}")
        if self.pos_weight <= 0:
            raise ConfigError(f"train.vision.pos_weight must be > 0, got {self.pos_weight}")
        if self.position_weight < 0:
            raise ConfigError(
                f"train.vision.position_weight must be >= 0 (0: no position target), got {self.position_weight}"
            )
        if self.target not in VISION_TARGETS:
            raise ConfigError(f"unknown train.vision.target '{self.target}' (choose from {', '.join(VISION_TARGETS)})")
        from aqf.sim.domains import DOMAIN_NAMES

        if not self.domains or len(set(self.domains)) != len(self.domains):
            raise ConfigError(f"train.vision.domains must name one or more distinct domains, got {self.domains}")
        bad = [d for d in self.domains if d not in DOMAIN_NAMES]
        if bad:
            raise ConfigError(f"train.vision.domains: unknown domain(s) {bad} (choose from {', '.join(DOMAIN_NAMES)})")
        if "shifted" in self.domains:
            raise ConfigError(
                "train.vision.domains may not hold 'shifted': it is the held-out test look the tower is scored on"
            )
        if self.scenes < len(self.domains):
            raise ConfigError(
                f"train.vision.scenes ({self.scenes}) must be at least one per domain of train.vision.domains"
            )

    def steps_for(self, backbone_source: str) -> int:
        """Steps of the phase for a backbone from ``backbone_source``: only the in-project tiny
        backbone gets one (a loaded Qwen2.5-VL brings its own pretrained vision encoder)."""
        return self.steps if backbone_source == "tiny" else 0


def check_tower_start(train: "TrainConfig", backbone_source: str) -> None:
    """Refuses a VL phase that would freeze a randomly initialised vision tower: ``vision_lr_scale``
    0 needs a pretrained tower, from phase 1 (``train.vision.steps`` > 0) or a loaded checkpoint."""
    if train.backbone.vision_lr_scale == 0 and backbone_source == "tiny" and train.vision.steps_for("tiny") == 0:
        raise ConfigError(
            "train.backbone.vision_lr_scale=0 freezes the vision tower, but this tiny backbone's tower is "
            "randomly initialised (train.vision.steps=0 and no --backbone checkpoint): set train.vision.steps "
            "> 0 for its phase 1, or train.backbone.vision_lr_scale > 0 to train it in the VL phase"
        )


PAPER_BATCH_SETUP: dict[str, tuple[int, int]] = {"direct_fusion": (16, 4), "action_qformer": (8, 8)}


@dataclass
class PolicyTrainConfig:
    """``aqf train policy`` settings (``train.policy``); defaults are the paper's (Supplement A.6).

    ``batch_setup``: per interface, (per-device batch, gradient-accumulation steps); the paper's
    16 x 4 (direct fusion) and 8 x 8 (Action QFormer) give both the same effective batch of 64.
    ``routing``: the gradient-routing setting (:mod:`aqf.model.routing`).
    ``schedules``: the loss-side schedules set on the model every step.
    ``grad_norm_every``: every this many steps the backbone's gradient norm of L_action alone is
    measured (an extra backward pass) and logged as ``grad_norm/backbone_action``; 0 turns it off.
    """

    steps: int = 6000
    lr: float = 2e-4
    action_lr_scale: float = 1.0  # interface + head learning rate relative to lr (backbone at lr)
    # the backbone's learning rate relative to lr (the action-pressure sweep's multiplier; the
    # paper trains it at lr)
    backbone_lr_scale: float = 1.0
    # a policy folder whose backbone and action weights the run starts from (warm start; "" for
    # the pretrained backbone and a fresh interface and head); the architectures must match
    init_from: str = ""
    lr_scheduler: str = "cosine"
    warmup_ratio: float = 0.05
    weight_decay: float = 0.0
    max_grad_norm: float = 0.5
    batch_setup: dict[str, tuple[int, int]] = field(default_factory=lambda: dict(PAPER_BATCH_SETUP))
    routing: str = "full_update"
    schedules: LossSchedules = field(default_factory=LossSchedules)
    logging_steps: int = 10
    save_steps: int = 500
    save_total_limit: int = 2
    grad_norm_every: int = 10
    val_fraction: float = 0.1  # of the episodes held out when no --val is given
    eval_rows: int = 64  # held-out rows of the open-loop report after training
    max_train_rows: int = 0  # > 0: train on the first this many rows only (debugging, overfit checks)
    # encoded training rows kept in memory (MB; 0 = encode every access): about 0.06 MB a row at
    # the tiny preset's 140 x 140 frames (the frame is kept, not its pixel values), so the study's
    # 10,868 rows take 0.6 GB
    encode_cache_mb: int = 2048
    # DataLoader processes that encode the next batches while this one trains (0: in-process; the
    # batches are the same either way: the sampler stays in this process and an item depends on
    # its index only); with workers the encode cache lives in them (persistent across epochs)
    loader_workers: int = 0
    # torch.compile the modules of compile_parts for the run (aqf.model.compiled; minutes of
    # compiling at the start, the same results to float rounding; a failure to compile falls back
    # to eager with a warning)
    compile: bool = False
    # which modules `compile` compiles (the others run eager): language_model, interface,
    # denoiser, vision_tower; what each buys and costs: `aqf bench train --variants compile=PART+PART`
    compile_parts: list[str] = field(
        default_factory=lambda: ["language_model", "interface", "denoiser", "vision_tower"]
    )

    def __post_init__(self) -> None:
        from aqf.model.interfaces.registry import interface_names
        from aqf.model.routing import ROUTINGS

        for name in ("steps", "logging_steps", "save_steps", "save_total_limit", "eval_rows"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.policy.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_train_rows < 0:
            raise ConfigError(f"train.policy.max_train_rows must be >= 0, got {self.max_train_rows}")
        if not 0 <= self.loader_workers <= 16:
            raise ConfigError(f"train.policy.loader_workers must be in [0, 16], got {self.loader_workers}")
        if self.encode_cache_mb < 0:
            raise ConfigError(f"train.policy.encode_cache_mb must be >= 0, got {self.encode_cache_mb}")
        if self.grad_norm_every < 0:
            raise ConfigError(f"train.policy.grad_norm_every must be >= 0, got {self.grad_norm_every}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"train.policy.lr must be in (0, 1), got {self.lr}")
        if not 0 < self.action_lr_scale <= 100:
            raise ConfigError(f"train.policy.action_lr_scale must be in (0, 100], got {self.action_lr_scale}")
        if not 0 < self.backbone_lr_scale <= 100:
            raise ConfigError(f"train.policy.backbone_lr_scale must be in (0, 100], got {self.backbone_lr_scale}")
        if not 0 <= self.warmup_ratio < 1:
            raise ConfigError(f"train.policy.warmup_ratio must be in [0, 1), got {self.warmup_ratio}")
        if not self.max_grad_norm > 0:
            raise ConfigError(f"train.policy.max_grad_norm must be > 0, got {self.max_grad_norm}")
        if self.lr_scheduler not in ("cosine", "linear", "constant_with_warmup"):
            raise ConfigError(
                f"unknown train.policy.lr_scheduler '{self.lr_scheduler}' "
                "(choose from cosine, linear, constant_with_warmup)"
            )
        from aqf.model.compiled import check_compile_parts

        self.compile_parts = list(check_compile_parts(self.compile_parts))
        if self.routing not in ROUTINGS:
            raise ConfigError(f"unknown gradient routing '{self.routing}' (choose from {', '.join(ROUTINGS)})")
        self.batch_setup = {**PAPER_BATCH_SETUP, **self.batch_setup}  # an override of one entry keeps the other
        for name, bs in self.batch_setup.items():
            if name not in interface_names():
                raise ConfigError(
                    f"train.policy.batch_setup has unknown interface '{name}' "
                    f"(choose from {', '.join(interface_names())})"
                )
            if bs[0] < 1 or bs[1] < 1:
                raise ConfigError(
                    f"train.policy.batch_setup.{name} must be (batch >= 1, accumulation >= 1), got {list(bs)}"
                )
        if not 0 <= self.val_fraction < 0.9:
            raise ConfigError(f"train.policy.val_fraction must be in [0, 0.9), got {self.val_fraction}")

    def batch_for(self, interface: str) -> tuple[int, int]:
        if interface not in self.batch_setup:
            raise ConfigError(f"train.policy.batch_setup has no entry for interface '{interface}'")
        return tuple(self.batch_setup[interface])


@dataclass
class TrainConfig:
    """``report_to``: the experiment trackers of both trainers, evaluation and reproduce
    (:mod:`aqf.tracking`: tensorboard, wandb, mlflow; ``[none]`` for none)."""

    vision: VisionPretrainConfig = field(default_factory=VisionPretrainConfig)
    backbone: PretrainConfig = field(default_factory=PretrainConfig)
    policy: PolicyTrainConfig = field(default_factory=PolicyTrainConfig)
    report_to: list[str] = field(default_factory=lambda: ["tensorboard"])

    def __post_init__(self) -> None:
        from aqf.tracking import check_names

        check_names(self.report_to)
