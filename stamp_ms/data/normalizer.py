"""Per-channel min/max normalisation to [-1, 1], fitted on training data and saved with the policy.

An nn.Module with buffers, so it travels inside the policy's state_dict and
a checkpoint alone is enough to run the policy in the data's units.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import nn

_EPS_RANGE = 1e-6


class MinMaxNormalizer(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("low", torch.zeros(dim))
        self.register_buffer("high", torch.ones(dim))

    @classmethod
    def fit(cls, data: np.ndarray | torch.Tensor) -> "MinMaxNormalizer":
        """Fit on (..., D) samples; a constant channel maps to 0."""
        x = torch.as_tensor(np.asarray(data), dtype=torch.float32).reshape(-1, np.shape(data)[-1])
        if x.shape[0] == 0:
            raise ValueError("cannot fit a normaliser on zero samples")
        if not torch.isfinite(x).all():
            raise ValueError("cannot fit a normaliser on data with NaN/inf")
        norm = cls(x.shape[1])
        norm.low.copy_(x.min(dim=0).values)
        norm.high.copy_(x.max(dim=0).values)
        return norm

    def _scale_offset(self) -> tuple[torch.Tensor, torch.Tensor]:
        span = self.high - self.low
        constant = span < _EPS_RANGE
        scale = torch.where(constant, torch.ones_like(span), 2.0 / span.clamp_min(_EPS_RANGE))
        offset = torch.where(constant, -self.low, -1.0 - self.low * scale)
        return scale, offset

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        scale, offset = self._scale_offset()
        return x * scale + offset

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        scale, offset = self._scale_offset()
        return (y - offset) / scale

    def save(self, path: str | os.PathLike) -> None:
        torch.save({"low": self.low.cpu(), "high": self.high.cpu()}, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "MinMaxNormalizer":
        d = torch.load(path, map_location="cpu", weights_only=True)
        norm = cls(d["low"].numel())
        norm.low.copy_(d["low"])
        norm.high.copy_(d["high"])
        return norm
