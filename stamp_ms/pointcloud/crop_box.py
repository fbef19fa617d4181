"""The workspace crop: an axis-aligned box. Its own module, so that the Open3D sampler (sampling.py) and the batched
torch one (batched_sampling.py), which stands in for it where Open3D is not installed, both use it without a circle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CropBox:
    """Axis-aligned box in world coordinates (metres); points outside are dropped."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.low) != 3 or len(self.high) != 3 or any(lo >= hi for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"crop box needs 3 lows strictly below 3 highs, got low={self.low} high={self.high}")

    def contains(self, points: np.ndarray) -> np.ndarray:
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        return np.all((points >= lo) & (points <= hi), axis=-1)
