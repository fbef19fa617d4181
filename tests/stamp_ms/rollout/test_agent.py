"""Per-env histories: spec padding as in training, resets, streaming = full window, batch independence."""

import numpy as np
import pytest
import torch

from stamp_ms.data import MinMaxNormalizer
from stamp_ms.data.window_dataset import WindowConfig, window_indices
from stamp_ms.models import make_config, make_policy
from stamp_ms.rollout.agent import PolicyAgent, chunk_noise

N = 64


def policy(name="stamp"):
    torch.manual_seed(0)
    cfg = make_config(name, "tiny", num_points=N)
    rng = np.random.default_rng(1)
    # non-trivial normalisers: actions fill about [-0.6, 0.6], so clipping rarely hides a difference
    act = MinMaxNormalizer.fit(torch.as_tensor(rng.uniform(-0.6, 0.6, (50, cfg.action_dim)), dtype=torch.float32))
    state = MinMaxNormalizer.fit(torch.as_tensor(rng.normal(size=(50, cfg.state_dim)), dtype=torch.float32))
    return make_policy(cfg, act, state).eval()


def frames(steps, envs, seed=0):
    rng = np.random.default_rng(seed)
    return [{"point_cloud": rng.normal(size=(envs, N, 3)).astype(np.float32), "agent_pos": rng.normal(size=(envs, 9)).astype(np.float32)}
            for _ in range(steps)]


@pytest.mark.parametrize("streaming", [True, False])
def test_chunks_use_the_training_windows_padding(streaming):
    p = policy()
    cfg = p.cfg
    wcfg = WindowConfig(cfg.obs_horizon, cfg.past_actions, cfg.action_horizon)
    agent = PolicyAgent(p, num_envs=1, streaming=streaming)
    agent.start(0, noise_key=99)
    obs = frames(10, 1)
    executed = torch.stack([agent.act(o, [0])[0] for o in obs]).numpy()
    plan_steps = range(0, 10, cfg.n_action_steps)  # a chunk of n_act actions at t = 0, n_act, 2 n_act, ...
    assert len(agent.plan_ms) == len(plan_steps) and len(agent.observe_ms) == 10 - len(plan_steps)
    pc = np.stack([o["point_cloud"][0] for o in obs])
    pos = np.stack([o["agent_pos"][0] for o in obs])
    for k, t in enumerate(plan_steps):
        w = window_indices(t, 100, wcfg)  # exactly what a training window at step t holds
        window = {"point_cloud": pc[w["frames"]][None], "agent_pos": pos[w["frames"]][None], "timesteps": w["frames"][None],
                  "past_actions": np.where(w["past_valid"][:, None], executed[w["past"]], 0)[None].astype(np.float32),
                  "past_action_mask": w["past_valid"][None]}
        want = p.predict_action({key: torch.as_tensor(v) for key, v in window.items()},
                                noise=chunk_noise(99, k, cfg.action_horizon, cfg.action_dim)[None])
        want = np.clip(want[0].numpy(), -1, 1)[: cfg.n_action_steps]
        got = executed[t: t + cfg.n_action_steps]
        np.testing.assert_allclose(got, want[: len(got)], atol=1e-5)


def test_window_history_repeats_the_first_frame_with_time_zero():
    agent = PolicyAgent(policy("flowpolicy"), num_envs=2, streaming=False)
    agent.start(0, 1)
    agent.start(1, 2)
    o0, o1 = frames(2, 2)
    agent.act(o0, [0, 1])
    window = {k: v.numpy() for k, v in agent.window.items()}
    np.testing.assert_array_equal(window["point_cloud"][1], np.stack([o0["point_cloud"][1]] * 2))
    np.testing.assert_array_equal(window["timesteps"], [[0, 0], [0, 0]])
    agent.act(o1, [0, 1])
    window = {k: v.numpy() for k, v in agent.window.items()}
    np.testing.assert_array_equal(window["point_cloud"][0], np.stack([o0["point_cloud"][0], o1["point_cloud"][0]]))
    np.testing.assert_array_equal(window["timesteps"], [[0, 1], [0, 1]])


@pytest.mark.parametrize("name,streaming", [("stamp", True), ("stamp", False), ("dp3", False)])
def test_a_reset_restarts_only_that_envs_history(name, streaming):
    """Env 1 starts a new episode at step 6 while env 0 goes on (and sits out two steps): each env's actions
    equal those of its own single-env agent, so histories neither leak across resets nor across envs."""
    p = policy(name)
    obs = frames(14, 2)
    both = PolicyAgent(p, 2, streaming=streaming)
    alone = [PolicyAgent(p, 1, streaming=streaming) for _ in range(3)]  # env 0; env 1 episode A; env 1 episode B
    both.start(0, 10), both.start(1, 20), alone[0].start(0, 10), alone[1].start(0, 20), alone[2].start(0, 21)
    worst = 0.0
    for k, o in enumerate(obs):
        if k == 6:
            both.start(1, 21)
        ids = [1] if k in (9, 10) else [0, 1]
        got = both.act(o, ids)
        for e, g in zip(ids, got, strict=True):
            single = alone[0] if e == 0 else alone[1 if k < 6 else 2]
            want = single.act({key: v[e: e + 1] for key, v in o.items()}, [0])[0]
            worst = max(worst, float(np.abs(g - want).max()))
    assert worst < 1e-5, worst  # batched vs single-env matmuls differ in rounding only


def test_streaming_agent_equals_the_full_window_agent():
    p = policy()
    stream, full = PolicyAgent(p, 2, streaming=True), PolicyAgent(p, 2, streaming=False)
    for a in (stream, full):
        a.start(0, 5), a.start(1, 6)
    worst = 0.0
    for k, o in enumerate(frames(20, 2, seed=3)):
        if k == 11:
            stream.start(0, 7), full.start(0, 7)
        worst = max(worst, float((stream.act(o, [0, 1]) - full.act(o, [0, 1])).abs().max()))
    assert worst < 1e-5, worst


def test_tensor_observations_give_the_numpy_results_and_noise_is_drawn_at_the_start():
    """A GPU simulator hands tensors: the same frames as tensors give the same actions as numpy frames, and an
    episode longer than `max_steps` draws its later chunks' noise on demand, equal to what it would have drawn."""
    p = policy()
    short, ref = PolicyAgent(p, 1, max_steps=3), PolicyAgent(p, 1, max_steps=100)
    short.start(0, 4), ref.start(0, 4)
    assert short.noise.shape[1] < ref.noise.shape[1]
    torch.testing.assert_close(short.noise[0, 0], chunk_noise(4, 0, p.cfg.action_horizon, p.cfg.action_dim))
    for o in frames(12, 1, seed=5):
        got = short.act({k: torch.as_tensor(v) for k, v in o.items()}, [0])
        assert torch.is_tensor(got) and got.shape == (1, p.cfg.action_dim)
        torch.testing.assert_close(got, ref.act(o, [0]), atol=1e-6, rtol=0)
