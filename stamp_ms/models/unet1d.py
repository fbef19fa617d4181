"""Conditional 1-D U-Net over the action horizon with FiLM in every residual block (spec §5).

The Diffusion Policy / DP3 design: kernel 5, GroupNorm 8, Mish; every residual
block gets a per-channel scale and bias from [flow-time embedding, cond].
With H = 4 and three widths the horizon goes 4 -> 2 -> 1 and back. Under bf16
autocast (an opt-in) the last 1x1 projection still runs in fp32 and the output is
fp32: the consistency loss differences two outputs of order Δt, finer than bf16's
8-bit mantissa resolves.
"""

from __future__ import annotations

import torch
from torch import nn

from stamp_ms.models.obs_encoder import sinusoidal_embedding


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResidualBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        # x (B, C_in, T), cond (B, cond_dim)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.block1(x) * scale + bias
        return self.block2(out) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, action_dim: int, global_cond_dim: int, down_dims: tuple[int, ...], kernel: int = 5,
                 groups: int = 8, time_embed_dim: int = 128) -> None:
        super().__init__()
        self.time_embed_dim = time_embed_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_embed_dim, 4 * time_embed_dim), nn.Mish(), nn.Linear(4 * time_embed_dim, time_embed_dim))
        cond_dim = time_embed_dim + global_cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        block = lambda i, o: FiLMResidualBlock(i, o, cond_dim, kernel, groups)

        self.down = nn.ModuleList()
        for k, (c_in, c_out) in enumerate(pairs):
            last = k == len(pairs) - 1
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out),
                                            nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, 2, 1)]))
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([block(2 * c_out, c_in), block(c_in, c_in), nn.ConvTranspose1d(c_in, c_in, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel, groups), nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, sample: torch.Tensor, time: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """sample (B, H, D_a), time (B,) flow/diffusion time, cond (B, global_cond_dim) -> (B, H, D_a)."""
        x = sample.transpose(1, 2)
        feat = torch.cat([self.time_mlp(sinusoidal_embedding(time, self.time_embed_dim)), cond], dim=-1)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, feat), feat)
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, feat)
        for res1, res2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res2(res1(x, feat), feat))
        head, project = self.final
        x = head(x)
        with torch.autocast(x.device.type, enabled=False):
            return project(x.float()).transpose(1, 2)
