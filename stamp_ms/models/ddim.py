"""DDIM action generation for the DP3 baseline (spec §7), with diffusers' scheduler as DP3 uses it.

100 training steps, squaredcos_cap_v2 betas, the network predicts the clean sample; 10 inference steps.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from stamp_ms.models.config import PolicyConfig

if TYPE_CHECKING:
    from diffusers.schedulers.scheduling_ddim import DDIMScheduler


def make_scheduler(cfg: PolicyConfig) -> DDIMScheduler:
    """Imports diffusers here, not at the top: it costs 2.3 s per process (measured), and only DP3 samples with it."""
    from diffusers.schedulers.scheduling_ddim import DDIMScheduler

    return DDIMScheduler(num_train_timesteps=cfg.ddim_train_steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                         set_alpha_to_one=True, steps_offset=0, prediction_type="sample")


def ddim_loss(scheduler: DDIMScheduler, a1: torch.Tensor, noise: torch.Tensor, u: torch.Tensor, denoiser) -> torch.Tensor:
    """Predict-the-sample loss at diffusion steps floor(u * train_steps)."""
    n = scheduler.config.num_train_timesteps
    timesteps = (u * n).long().clamp(max=n - 1)
    noisy = scheduler.add_noise(a1, noise, timesteps)
    return torch.nn.functional.mse_loss(denoiser(noisy, timesteps.float()), a1)


@torch.no_grad()
def ddim_sample(scheduler: DDIMScheduler, steps: int, denoiser, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    scheduler.set_timesteps(steps)
    for t in scheduler.timesteps:
        pred = denoiser(x, t.to(x.device).float().expand(x.shape[0]))
        x = scheduler.step(pred, t, x, generator=generator).prev_sample
    return x
