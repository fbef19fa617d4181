"""Exponential moving average of a model's weights (Diffusion Policy's schedule: power 0.75, max 0.9999).

The EMA copy holds the weights used for evaluation (spec §8) and, with teacher "eval-ema", the consistency
teacher too. Teacher "ema" keeps a second EMA of its own with a constant decay (`decay=`), as a consistency
model's target network (spec §6).
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999, decay: float | None = None) -> None:
        """Diffusion Policy's warm-up schedule (power, max_decay), or a constant `decay` from the first update on."""
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power = power
        self.max_decay = max_decay
        self.constant = decay
        self.step = 0

    def decay(self) -> float:
        if self.constant is not None:
            return self.constant
        if self.step <= 0:
            return 0.0
        return min(self.max_decay, 1.0 - (1.0 + self.step) ** -self.power)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for e, p in zip(self.model.parameters(), model.parameters()):
            e.lerp_(p.detach(), 1.0 - d)
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)
        self.step += 1

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "step": self.step}

    def load_state_dict(self, d: dict) -> None:
        self.model.load_state_dict(d["model"])
        self.step = int(d["step"])
