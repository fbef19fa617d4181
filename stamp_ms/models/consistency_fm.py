"""Consistency flow matching (spec §6, paper eq. 15) and its one-step sampler.

Flow time t in [0, 1]: t = 0 noise, t = 1 data, x_t = t a_1 + (1 - t) a_0.
K segments with edges linspace(0, 1, K+1); the segment end s is taken from t.
  student  v_t = nu_theta(t, x_t, cond),      f_t = x_t + (s - t) v_t
  teacher  v_r = nu_teacher(r, x_r, cond'),   f_r = x_r + (s - r) v_r   (r = min(t + dt, 1))
           when r reaches s, f_r is the true point s a_1 + (1 - s) a_0
  L = mean lambda^i |f_t - f_r|^2 + alpha mean |v_t - v_r|^2 (velocity term only where r < s; lambda^i the weight
      of t's segment i, eq. 15, uniform by default)
Hybrid inpainting reveals a prefix of the future actions with probability p.
The network sees flow time as t * 99. The loss is formed in fp32 even under bf16
autocast: f_t - f_r is a difference of O(1) terms that should agree to O(dt).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from stamp_ms.models.config import PolicyConfig

TIME_SCALE = 99.0
VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x, t) -> v, cond already bound


@dataclass
class FlowNoise:
    """Every random draw of one CFM loss, made up front so a batch's loss is a pure function of it."""

    a0: torch.Tensor  # (B, H, D) noise
    u: torch.Tensor  # (B,) uniform in [0, 1): flow time for CFM, diffusion step for DDIM
    reveal: torch.Tensor  # (B, H) bool: inpainted (revealed) action steps

    @classmethod
    def sample(cls, cfg: PolicyConfig, batch: int, generator: torch.Generator | None = None, device: str | torch.device = "cpu") -> "FlowNoise":
        H, D = cfg.action_horizon, cfg.action_dim
        a0 = torch.randn(batch, H, D, generator=generator)
        u = torch.rand(batch, generator=generator)
        use = torch.rand(batch, generator=generator) < cfg.inpaint_prob
        length = torch.randint(1, max(H, 2), (batch,), generator=generator)  # 1 .. H-1
        reveal = (torch.arange(H)[None, :] < length[:, None]) & use[:, None] & (H > 1)
        return cls(a0.to(device), u.to(device), reveal.to(device))

    def slice(self, sl: slice) -> "FlowNoise":
        return FlowNoise(self.a0[sl], self.u[sl], self.reveal[sl])

    def to(self, device: str | torch.device) -> "FlowNoise":
        return FlowNoise(self.a0.to(device), self.u.to(device), self.reveal.to(device))


def segment_end(t: torch.Tensor, segments: int) -> torch.Tensor:
    return torch.ceil(t * segments).clamp(1, segments) / segments


def segment_weight(cfg: PolicyConfig, s: torch.Tensor) -> torch.Tensor | float:
    """lambda^i of each sample, i the segment that ends at s (cfg.cfm_segment_weights; 1 where none are given)."""
    if not cfg.cfm_segment_weights:
        return 1.0
    index = (s * cfg.cfm_segments).round().long() - 1
    return torch.tensor(cfg.cfm_segment_weights, dtype=torch.float32, device=s.device)[index]


def cfm_loss(cfg: PolicyConfig, a1: torch.Tensor, noise: FlowNoise, student: VelocityFn, teacher: VelocityFn) -> tuple[torch.Tensor, dict[str, float]]:
    """Loss over the hidden (not revealed) entries. `teacher` runs under no_grad unless cfg.teacher == 'online'
    (FlowPolicy: the online weights, with gradient through both branches)."""
    a1, a0 = a1.float(), noise.a0.float()
    t = cfg.cfm_eps + (1.0 - cfg.cfm_eps) * noise.u
    r = (t + cfg.cfm_delta_t).clamp(max=1.0)
    s = segment_end(t, cfg.cfm_segments)
    tb, rb, sb = t[:, None, None], r[:, None, None], s[:, None, None]
    reveal = noise.reveal[..., None]
    x_t = torch.where(reveal, a1, tb * a1 + (1 - tb) * a0)
    x_r = torch.where(reveal, a1, rb * a1 + (1 - rb) * a0)

    v_t = student(x_t, t).float()
    f_t = x_t + (sb - tb) * v_t
    if cfg.teacher == "online":
        v_r = teacher(x_r, r).float()
    else:
        with torch.no_grad():
            v_r = teacher(x_r, r).float()
    at_end = (r >= s)[:, None, None]
    f_r = torch.where(at_end, sb * a1 + (1 - sb) * a0, x_r + (sb - rb) * v_r)

    # Per-sample means over the hidden entries, then the batch mean: so the loss of a batch split
    # over DDP ranks averages to the loss of the whole batch.
    hidden = (~reveal).to(a1.dtype).expand_as(a1)
    consistency = (segment_weight(cfg, s) * ((f_t - f_r) ** 2 * hidden).sum((1, 2)) / hidden.sum((1, 2)).clamp_min(1.0)).mean()
    vel_mask = hidden * (~at_end).to(a1.dtype)
    velocity = (((v_t - v_r) ** 2 * vel_mask).sum((1, 2)) / vel_mask.sum((1, 2)).clamp_min(1.0)).mean()
    loss = consistency + cfg.cfm_alpha * velocity
    return loss, {"loss_consistency": consistency.item(), "loss_velocity": velocity.item()}


def cfm_sample(cfg: PolicyConfig, velocity: VelocityFn, a0: torch.Tensor) -> torch.Tensor:
    """One step from pure noise (eq. 14 at t = eps), or `inference_steps` Euler steps from eps to 1."""
    n = cfg.inference_steps
    ts = torch.linspace(cfg.cfm_eps, 1.0, n + 1, device=a0.device)
    x = a0
    for k in range(n):
        t = ts[k].expand(a0.shape[0])
        x = x + (ts[k + 1] - ts[k]) * velocity(x, t)
    return x
