"""Action prior (spec §4, paper eq. 4): a GRU over the k_a past (normalised) actions; its last hidden state."""

from __future__ import annotations

import torch
from torch import nn


class ActionPrior(nn.Module):
    def __init__(self, action_dim: int, hidden: int) -> None:
        super().__init__()
        self.gru = nn.GRU(action_dim, hidden, num_layers=1, batch_first=True)

    def forward(self, past_actions: torch.Tensor) -> torch.Tensor:  # (B, k_a, D_a) -> (B, hidden)
        _, h = self.gru(past_actions)
        return h[-1]
