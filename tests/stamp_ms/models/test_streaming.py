"""Streaming inference equals recomputing the whole window, across episode starts and resets."""

import numpy as np
import pytest
import torch

from stamp_ms.data.window_dataset import window_indices
from stamp_ms.models import make_config, make_policy
from stamp_ms.models.streaming import StreamingPolicy


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.gpu)])
@pytest.mark.parametrize("time_index", ["absolute", "window"])
def test_streaming_equals_full_window_recompute(time_index, device):
    torch.manual_seed(0)
    cfg = make_config("stamp", "tiny", num_points=48, time_index=time_index)
    policy = make_policy(cfg).eval().to(device)
    wcfg = cfg.window_config()
    rng = np.random.default_rng(0)
    # two environments whose episodes end at different steps (lengths 13 then 9; 6 then 16)
    lengths = [[13, 9], [6, 16]]
    episodes = [[{"pc": rng.normal(size=(n, 48, 3)).astype(np.float32), "pos": rng.normal(size=(n, 9)).astype(np.float32),
                  "act": rng.uniform(-1, 1, (n, 4)).astype(np.float32)} for n in env] for env in lengths]
    schedule = [[(e, t) for e, n in enumerate(env) for t in range(n)] for env in lengths]  # per env: (episode, step)
    stream = StreamingPolicy(policy, num_envs=2)
    worst = 0.0
    for k in range(22):
        frames, windows = [], []
        for env in range(2):
            e, t = schedule[env][k]
            ep = episodes[env][e]
            w = window_indices(t, lengths[env][e], wcfg)
            windows.append({"point_cloud": ep["pc"][w["frames"]], "agent_pos": ep["pos"][w["frames"]], "timesteps": w["frames"],
                            "past_actions": np.where(w["past_valid"][:, None], ep["act"][w["past"]], 0), "past_action_mask": w["past_valid"]})
            frames.append({"point_cloud": ep["pc"][t], "agent_pos": ep["pos"][t], "timesteps": np.int64(t),
                           "past_actions": windows[-1]["past_actions"], "past_action_mask": w["past_valid"]})
        stack = lambda items: {key: torch.as_tensor(np.stack([it[key] for it in items]), device=device) for key in items[0]}
        noise = torch.randn(2, cfg.action_horizon, cfg.action_dim).to(device)
        streamed = stream.step(stack(frames), noise=noise)
        full = policy.predict_action(stack(windows), noise=noise)
        worst = max(worst, (streamed - full).abs().max().item())
    assert worst < 1e-5, worst
