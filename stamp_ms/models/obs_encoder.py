"""Spatiotemporal feature extractor (spec §1, paper IV-A): one token per frame.

    point cloud (N, 3) -> per-point MLP 3-64-128-256 (LN+ReLU) -> max-pool -> Linear 256-64 -> LN  [+ phi(t)]
    agent state (D_s)  -> MLP D_s-64-64                                                            [+ phi(t)]
    concat -> Linear(128 -> D_o) -> LN = o_t      (fuse_frame off, DP3 / FlowPolicy: the 128-d concat is the token)

`features` (the two branches, concatenated) is the expensive part and depends on
the frame only; `tokens` adds the time embedding and fuses. phi(t) embeds the
frame's absolute episode step by default, so a frame's token does not depend on
which window it sits in (this makes exact streaming possible); with the
window-relative index (an ablation) only the features are shared.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from stamp_ms.models.config import PolicyConfig


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(...,) float steps -> (..., dim) sin/cos features (Transformer / DDPM style)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[..., None] * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class PointEncoder(nn.Module):
    def __init__(self, dims: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d_in = 3
        for d in dims:
            layers += [nn.Linear(d_in, d), nn.LayerNorm(d), nn.ReLU()]
            d_in = d
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(d_in, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: torch.Tensor) -> torch.Tensor:  # (F, N, 3) -> (F, out)
        return self.head(self.mlp(points).amax(dim=1))  # amax: the max without its indices (cheaper)


class StateEncoder(nn.Module):
    def __init__(self, state_dim: int, dims: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d_in = state_dim
        for i, d in enumerate(dims):
            layers.append(nn.Linear(d_in, d))
            if i < len(dims) - 1:
                layers.append(nn.ReLU())
            d_in = d
        self.mlp = nn.Sequential(*layers)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(state)


class FrameEncoder(nn.Module):
    """(points, state, time index) of F frames -> F tokens of width cfg.frame_dim."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.points = PointEncoder(cfg.point_dims, cfg.point_out)
        self.state = StateEncoder(cfg.state_dim, cfg.state_dims)
        self.time_dim = cfg.point_out
        self.time_embedding = cfg.time_embedding
        if cfg.time_embedding:
            self.time_to_points = nn.Linear(self.time_dim, cfg.point_out)
            self.time_to_state = nn.Linear(self.time_dim, cfg.state_dims[-1])
        width = cfg.point_out + cfg.state_dims[-1]
        self.fuse = nn.Sequential(nn.Linear(width, cfg.token_dim), nn.LayerNorm(cfg.token_dim)) if cfg.fuse_frame else nn.Identity()

    def features(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """(F, N, 3), (F, D_s) -> [z_pc, z_s] (F, 128)."""
        return torch.cat([self.points(points), self.state(state)], dim=-1)

    def tokens(self, features: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """(..., 128) features and (...) time indices -> (..., frame_dim) tokens."""
        if self.time_embedding:
            phi = sinusoidal_embedding(steps, self.time_dim)
            features = features + torch.cat([self.time_to_points(phi), self.time_to_state(phi)], dim=-1)
        return self.fuse(features)

    def forward(self, points: torch.Tensor, state: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        return self.tokens(self.features(points, state), steps)
