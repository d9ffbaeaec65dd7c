"""The policy head (paper §3.4, Supplement A.5): projector -> conditional diffusion denoiser over
the action chunk, an optional progress-to-go head, the masked denoising loss and batched few-step
sampling. The denoiser (:mod:`.denoiser`) and the noise schedulers (diffusers) are separate parts.

Actions here are normalised (:class:`~aqf.model.policy.processor_policy.ActionNormalizer`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from aqf.model.policy.configuration_policy import DiffusionHeadConfig
from aqf.model.policy.denoiser import ConditionalUnet1D


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The masked per-step MSE: the squared error averaged over the last dim per step, averaged over a
    sample's valid steps, then over the batch (a sample without valid steps contributes 0).

    Each sample weighs the same whatever its number of valid steps, so the loss of a batch split
    across processes or accumulation steps equals the loss of the whole batch.

    Shapes: ``pred`` / ``target`` (B, H, A) or (B, H); ``mask`` (B, H) bool.
    """
    err = (pred.float() - target.float()) ** 2
    if err.dim() == 3:
        err = err.mean(-1)
    m = mask.to(err.dtype)
    per_sample = (err * m).sum(1) / m.sum(1).clamp_min(1.0)
    return per_sample.mean()


def seeded_noise(seeds: list[int], num_samples: int, cfg: DiffusionHeadConfig) -> torch.Tensor:
    """Initial noise (B, num_samples, H, action_dim), row b drawn from its own seed ``seeds[b]``, so a
    row's samples do not depend on which other rows share its batch."""
    return torch.stack(
        [
            torch.randn((num_samples, cfg.horizon, cfg.action_dim), generator=torch.Generator().manual_seed(int(s)))
            for s in seeds
        ]
    )


def make_schedulers(cfg: DiffusionHeadConfig):
    """(training scheduler, sampling scheduler) from diffusers, on the same beta schedule."""
    from diffusers import DDIMScheduler, DDPMScheduler

    common = dict(
        num_train_timesteps=cfg.train_timesteps,
        beta_schedule=cfg.beta_schedule,
        clip_sample=cfg.clip_sample,
        prediction_type=cfg.prediction_type,
    )
    train = DDPMScheduler(**common, variance_type="fixed_small")
    sample = (
        DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)
        if cfg.sampler == "ddim"
        else DDPMScheduler(**common, variance_type="fixed_small")
    )
    return train, sample


@dataclass
class HeadLoss:
    total: torch.Tensor  # action + progress_weight * progress
    action: torch.Tensor  # masked denoising MSE (detached)
    progress: torch.Tensor | None = None  # masked progress MSE (detached; None without the progress head)


class DiffusionPolicyHead(nn.Module):
    """``loss(z, A, mask)`` trains; ``sample(z, n)`` draws n chunks per row in one batched call.

    Args:
        d_z: width of the action-facing representation ``z``.
    """

    def __init__(self, cfg: DiffusionHeadConfig, d_z: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.projector = nn.Sequential(
            nn.LayerNorm(d_z), nn.Linear(d_z, cfg.cond_dim), nn.GELU(), nn.Linear(cfg.cond_dim, cfg.cond_dim)
        )
        self.denoiser = ConditionalUnet1D(
            cfg.action_dim,
            cfg.cond_dim,
            tuple(cfg.down_dims),
            cfg.kernel_size,
            cfg.n_groups,
            cfg.step_embed_dim,
            cfg.matmul_conv_below,
        )
        self.progress_head = (
            nn.Sequential(nn.Linear(cfg.cond_dim, cfg.cond_dim), nn.GELU(), nn.Linear(cfg.cond_dim, cfg.horizon))
            if cfg.progress_weight > 0
            else None
        )
        self.train_scheduler, self.sample_scheduler = make_schedulers(cfg)

    def draw_noise(
        self, batch: int, generator: torch.Generator | None = None, device=None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Gaussian noise (B, H, A) and diffusion steps (B,) for :meth:`loss`."""
        noise = torch.randn((batch, self.cfg.horizon, self.cfg.action_dim), generator=generator, device=device)
        steps = torch.randint(0, self.cfg.train_timesteps, (batch,), generator=generator, device=device)
        return noise, steps

    def loss(
        self,
        z: torch.Tensor,
        actions: torch.Tensor,
        mask: torch.Tensor,
        progress: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        timesteps: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> HeadLoss:
        """``z`` (B, d_z), ``actions`` (B, H, A) normalised, ``mask`` (B, H), ``progress`` (B, H).
        ``noise`` / ``timesteps`` default to draws from ``generator``."""
        if noise is None or timesteps is None:
            noise, timesteps = self.draw_noise(z.shape[0], generator, z.device)
        cond = self.projector(z)
        x = actions.to(cond.dtype)
        noise = noise.to(x)
        noisy = self.train_scheduler.add_noise(x, noise, timesteps)
        pred = self.denoiser(noisy, timesteps, cond)
        action_loss = masked_mse(pred, self.target(x, noise, timesteps), mask)
        total = action_loss
        prog = None
        if self.progress_head is not None and progress is not None:
            prog = masked_mse(torch.sigmoid(self.progress_head(cond)), progress, mask)
            total = total + self.cfg.progress_weight * prog
            prog = prog.detach()
        return HeadLoss(total, action_loss.detach(), prog)

    def target(self, actions: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """What the denoiser regresses (B, H, A): the noise, the clean chunk or the velocity."""
        kind = self.cfg.prediction_type
        if kind == "epsilon":
            return noise
        if kind == "sample":
            return actions
        return self.train_scheduler.get_velocity(actions, noise, timesteps)

    @torch.no_grad()
    def sample(
        self,
        z: torch.Tensor,
        num_samples: int | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        noise: torch.Tensor | None = None,
        denoiser=None,
    ) -> torch.Tensor:
        """(B, N, H, A) normalised chunks, N = ``num_samples`` (default ``cfg.num_samples``), denoised
        with the configured sampler over ``steps`` (default ``cfg.inference_steps``) steps.

        ``noise`` (B, N, H, A), when given, is the initial noise (so that each row's samples can come
        from its own generator); otherwise it is drawn from ``generator``. DDIM (eta 0) is then
        deterministic; DDPM also draws per-step noise from ``generator``. ``denoiser``: a callable to
        use instead of ``self.denoiser`` (e.g. a ``torch.compile``-d copy of it)."""
        n = int(num_samples or self.cfg.num_samples)
        B = z.shape[0]
        cond = self.projector(z).repeat_interleave(n, 0)
        shape = (B * n, self.cfg.horizon, self.cfg.action_dim)
        if noise is not None:
            if tuple(noise.shape) != (B, n, self.cfg.horizon, self.cfg.action_dim):
                raise ValueError(
                    f"initial noise must have shape {(B, n, self.cfg.horizon, self.cfg.action_dim)}, "
                    f"got {tuple(noise.shape)}"
                )
            x = noise.reshape(shape).to(device=z.device, dtype=cond.dtype)
        else:
            x = torch.randn(shape, generator=generator, device=z.device, dtype=cond.dtype)
        sched = self.sample_scheduler
        sched.set_timesteps(int(steps or self.cfg.inference_steps), device=z.device)
        denoiser = self.denoiser if denoiser is None else denoiser
        for t in sched.timesteps:
            pred = denoiser(x, t.expand(B * n).to(z.device), cond)
            x = sched.step(pred, t, x, generator=generator).prev_sample
        return x.view(B, n, self.cfg.horizon, self.cfg.action_dim)

    @torch.no_grad()
    def predict_progress(self, z: torch.Tensor) -> torch.Tensor | None:
        """(B, H) progress-to-go in [0, 1], or None without the progress head."""
        if self.progress_head is None:
            return None
        return torch.sigmoid(self.progress_head(self.projector(z)))
