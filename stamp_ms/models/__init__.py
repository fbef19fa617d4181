"""STAMP and its baselines: config, building blocks, the policy."""

from stamp_ms.models.config import POLICIES, UNET_PRESETS, PolicyConfig, make_config
from stamp_ms.models.ema import EMA
from stamp_ms.models.policy import Policy, make_policy

__all__ = ["EMA", "POLICIES", "UNET_PRESETS", "Policy", "PolicyConfig", "make_config", "make_policy"]
