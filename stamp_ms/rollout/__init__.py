"""A trained policy facing environments, without any simulator: per-env histories and chunks (the agent), and
rollout videos. The episode runner that drives simulators sits above, in `train.rollout`."""

from stamp_ms.rollout.agent import PolicyAgent

__all__ = ["PolicyAgent"]
