"""Issue #23: the windows the evaluation agent builds in closed loop are the windows training read from the file.

A stored demo is replayed through `PolicyAgent` (`stamp_ms.rollout.demo_replay`: its observations fed in order,
its own actions as the past actions: teacher forcing), with a real checkpoint. Every window the agent hands the
policy (clouds, agent_pos, time indices, past actions and their mask, the padding at the episode's start) must equal
`WindowDataset.read_window` at that step, the executed actions must be the policy's actions on the dataset's window
with the agent's noise, and the streaming agent (STAMP's memory carried across steps) must act as the full-window one.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from stamp_ms.checkpoint import policy_from_checkpoint
from stamp_ms.data import WindowDataset
from stamp_ms.rollout.agent import chunk_noise
from stamp_ms.rollout.demo_replay import replay_demo
from tests.train.conftest import tiny_checkpoint

NOISE_KEY = 7


def replay(policy, demo: dict[str, np.ndarray], streaming: bool) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
    """The demo through `replay_demo` (its actions as the past actions); the agent's actions and the windows it planned on."""
    seen: list[dict[str, torch.Tensor]] = []
    plan = policy.predict_action

    def recording(batch, **kw):
        seen.append({k: v.clone() for k, v in batch.items()})
        return plan(batch, **kw)

    policy.predict_action = recording  # the real policy, its inputs kept
    try:
        actions = replay_demo(policy, demo, NOISE_KEY, streaming=streaming)
    finally:
        del policy.predict_action
    return actions, seen


@pytest.fixture(scope="module")
def trained(small_dataset, tmp_path_factory):
    policy, _ = policy_from_checkpoint(tiny_checkpoint(small_dataset, tmp_path_factory.mktemp("windows"), steps=6))
    with h5py.File(small_dataset, "r") as f:
        g = f["data/demo_0"]
        demo = {"point_cloud": g["obs/point_cloud"][()], "agent_pos": g["obs/agent_pos"][()], "actions": g["actions"][()]}
    return policy, demo


def test_every_window_of_a_replayed_demo_is_the_training_window(trained, small_dataset):
    policy, demo = trained
    cfg = policy.cfg
    assert policy.uses_memory and cfg.past_actions > 0 and cfg.obs_horizon > 1  # STAMP: history, past actions, time
    data = WindowDataset(small_dataset, cfg.window_config(), split=None)
    assert data.demos[0] == "demo_0"
    actions, seen = replay(policy, demo, streaming=False)
    n_act, T = cfg.n_action_steps, len(demo["actions"])
    assert len(seen) == -(-T // n_act)
    for j, window in enumerate(seen):
        t = j * n_act
        stored = {k: torch.as_tensor(v)[None] for k, v in data.read_window(0, t).items()}
        for key in ("point_cloud", "agent_pos", "timesteps", "past_actions", "past_action_mask"):
            assert torch.equal(window[key].to(stored[key].dtype), stored[key]), (t, key)
        chunk = policy.predict_action({k: stored[k] for k in window}, noise=chunk_noise(NOISE_KEY, j, cfg.action_horizon, cfg.action_dim)[None])
        executed = chunk[0, :n_act][: T - t]  # replay_demo does not clip to the environment's bounds
        assert torch.equal(actions[t:t + n_act], executed), t
    assert seen[0]["timesteps"].eq(0).all() and not seen[0]["past_action_mask"].any()  # the episode's start: frame 0 repeated


def test_the_streaming_agent_acts_as_the_full_window_one(trained):
    policy, demo = trained
    full, _ = replay(policy, demo, streaming=False)
    streamed, _ = replay(policy, demo, streaming=True)
    assert torch.allclose(streamed, full, atol=1e-5), (streamed - full).abs().max()
