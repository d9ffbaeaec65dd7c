"""Config dataclasses of the policy side (``aqf.model.policy``): projector, diffusion head, sampler,
progress head, action normalisation."""

from __future__ import annotations

from dataclasses import dataclass

from aqf.data.chunks import DEFAULT_HORIZON
from aqf.errors import require as _check

SAMPLERS: tuple[str, ...] = ("ddim", "ddpm")
BETA_SCHEDULES: tuple[str, ...] = ("squaredcos_cap_v2", "linear", "scaled_linear")
PREDICTION_TYPES: tuple[str, ...] = ("epsilon", "sample", "v_prediction")


@dataclass
class DiffusionHeadConfig:
    """Conditional diffusion policy head over the (H, 4) action chunk.

    ``cond_dim``: width of the projected action-facing representation that conditions every FiLM
    block of the 1D temporal U-Net (``down_dims`` channels per level, ``kernel_size`` along time).
    Training: DDPM over ``train_timesteps`` steps (diffusers ``DDPMScheduler``); the denoiser predicts
    ``prediction_type``: ``epsilon`` (the noise, the paper's objective), ``sample`` (the clean chunk)
    or ``v_prediction`` (``sqrt(a) eps - sqrt(1 - a) x0``), with the MSE taken against that target.
    The three differ in how the loss weighs the diffusion steps: the noise's error counts the clean
    chunk's error with weight ``a / (1 - a)``, which vanishes at the noisiest steps, where only the
    condition can say where the chunk goes.
    Sampling: ``sampler`` ``ddim`` (default, ``inference_steps`` steps) or ``ddpm`` (the ancestral
    chain on ``inference_steps`` of the training steps; ``inference_steps = train_timesteps`` is the
    full chain). ``num_samples`` trajectories per observation are drawn in one batched call.
    Actions are normalised before the head: positions divided by ``position_scale`` metres (a chunk
    spans at most 2 m at the robot's limits), headings kept as unit vectors.
    ``progress_weight > 0`` adds the progress-to-go head (masked regression of the (H,) progress).
    ``noise_draws``: diffusion (noise, step) draws per training sample; the loss averages them. The
    expected loss is the same as with one draw, with lower variance for the price of a larger head
    batch only (the backbone and interface run once per sample); measured on the tiny head, 4x the
    draws per step learnt about as fast as 4x the batch.
    ``matmul_conv_below``: gradient-free CPU batches of fewer rows (observations x samples) compute
    the U-Net's 1-D convolutions as one matrix multiply each (:class:`~.denoiser.Conv1d`): torch's
    kernels have a fixed cost per call that dominates one robot's 8-sample batch. Training and
    larger batches keep torch's kernels; 0 = always torch's (``aqf bench inference`` measures both).
    """

    horizon: int = DEFAULT_HORIZON  # the run's one chunk length: data and evaluation follow it
    action_dim: int = 4
    cond_dim: int = 256
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 3
    n_groups: int = 8
    step_embed_dim: int = 64
    train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    sampler: str = "ddim"
    inference_steps: int = 10
    num_samples: int = 8
    position_scale: float = 2.0
    progress_weight: float = 0.0
    noise_draws: int = 1
    matmul_conv_below: int = 32

    def __post_init__(self) -> None:
        p = "policy.head"
        _check(1 <= self.horizon <= 64, f"{p}.horizon must be in [1, 64], got {self.horizon}")
        _check(self.action_dim >= 1, f"{p}.action_dim must be >= 1, got {self.action_dim}")
        _check(
            len(self.down_dims) >= 1 and all(d >= self.n_groups and d % self.n_groups == 0 for d in self.down_dims),
            f"{p}.down_dims {list(self.down_dims)} must be multiples of n_groups ({self.n_groups})",
        )
        _check(
            self.horizon % (2 ** (len(self.down_dims) - 1)) == 0,
            f"{p}.horizon ({self.horizon}) must be divisible by 2^(levels-1) = {2 ** (len(self.down_dims) - 1)}",
        )
        _check(self.kernel_size % 2 == 1, f"{p}.kernel_size must be odd, got {self.kernel_size}")
        _check(
            self.cond_dim >= 1 and self.step_embed_dim >= 2 and self.step_embed_dim % 2 == 0,
            f"{p}.cond_dim must be >= 1 and step_embed_dim even",
        )
        _check(self.train_timesteps >= 2, f"{p}.train_timesteps must be >= 2, got {self.train_timesteps}")
        _check(
            self.beta_schedule in BETA_SCHEDULES,
            f"unknown {p}.beta_schedule '{self.beta_schedule}' (choose from {', '.join(BETA_SCHEDULES)})",
        )
        _check(
            self.prediction_type in PREDICTION_TYPES,
            f"unknown {p}.prediction_type '{self.prediction_type}' (choose from {', '.join(PREDICTION_TYPES)})",
        )
        _check(self.sampler in SAMPLERS, f"unknown {p}.sampler '{self.sampler}' (choose from {', '.join(SAMPLERS)})")
        _check(
            1 <= self.inference_steps <= self.train_timesteps,
            f"{p}.inference_steps must be in [1, train_timesteps = {self.train_timesteps}], got {self.inference_steps}",
        )
        _check(self.num_samples >= 1, f"{p}.num_samples must be >= 1, got {self.num_samples}")
        _check(self.position_scale > 0, f"{p}.position_scale must be > 0, got {self.position_scale}")
        _check(1 <= self.noise_draws <= 64, f"{p}.noise_draws must be in [1, 64], got {self.noise_draws}")
        _check(self.matmul_conv_below >= 0, f"{p}.matmul_conv_below must be >= 0, got {self.matmul_conv_below}")
        _check(self.progress_weight >= 0, f"{p}.progress_weight must be >= 0, got {self.progress_weight}")
