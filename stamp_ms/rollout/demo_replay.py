"""A stored demo played through the evaluation agent in open loop: the check that a rollout's windows are training's.

The agent is given the demo's observations in order and, after every step, the demo's own action as the action it
executed (teacher forcing). Every window it then builds (history, time indices, past actions, the padding at the
episode's start) should be the window `WindowDataset` reads at that step, so its actions should be the policy's
actions on those windows. Their error against the demo is then the held-out action error at the steps a rollout
plans on (one chunk every n_act steps, from the agent's own noise), not at every step as training measures it.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from stamp_ms.models.policy import Policy
from stamp_ms.rollout.agent import PolicyAgent


def replay_demo(policy: Policy, demo: Mapping[str, np.ndarray], noise_key: int, streaming: bool = True) -> torch.Tensor:
    """The agent's executed actions (T, D_a) over the demo (point_cloud (T, N, 3), agent_pos (T, D_s), actions (T, D_a)),
    unclipped: the held-out error compares the policy's actions, not the environment's bounds."""
    T = len(demo["actions"])
    agent = PolicyAgent(policy, 1, streaming=streaming, action_low=-np.inf, action_high=np.inf, max_steps=T)
    agent.start(0, noise_key)
    executed = []
    for t in range(T):
        obs = {"point_cloud": demo["point_cloud"][t][None], "agent_pos": demo["agent_pos"][t][None]}
        executed.append(agent.act(obs, [0])[0])
        agent.force_past_actions([0], demo["actions"][t][None])
    return torch.stack(executed)
