"""Adaptive fusion (spec §3, paper IV-C): gate each memory read-out with the current token, then project.

    g_l = sigmoid(MLP_g([o_now, r_l]));  f_l = g_l * o_now + (1 - g_l) * r_l   (gating off: f_l = r_l)
    c_mem = Proj([o_now, f_0, ..., f_L])
"""

from __future__ import annotations

import torch
from torch import nn


class GatedFusion(nn.Module):
    def __init__(self, token_dim: int, num_readouts: int, cond_dim: int, use_gating: bool) -> None:
        super().__init__()
        self.use_gating = use_gating
        if use_gating:
            self.gates = nn.ModuleList(
                nn.Sequential(nn.Linear(2 * token_dim, token_dim), nn.ReLU(), nn.Linear(token_dim, token_dim))
                for _ in range(num_readouts)
            )
        self.proj = nn.Sequential(
            nn.Linear((num_readouts + 1) * token_dim, cond_dim), nn.LayerNorm(cond_dim), nn.Mish(), nn.Linear(cond_dim, cond_dim)
        )
        self.last_gates: list[torch.Tensor] = []  # for inspection and tests

    def forward(self, o_now: torch.Tensor, readouts: list[torch.Tensor]) -> torch.Tensor:
        fused = []
        self.last_gates = []
        for i, r in enumerate(readouts):
            if self.use_gating:
                g = torch.sigmoid(self.gates[i](torch.cat([o_now, r], dim=-1)))
                self.last_gates.append(g.detach())
                fused.append(g * o_now + (1 - g) * r)
            else:
                fused.append(r)
        return self.proj(torch.cat([o_now, *fused], dim=-1))  # (B, D_c)
