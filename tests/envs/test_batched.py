"""The batched rollout protocol over worker processes, on real MetaWorld: tensors, subsets, start states, lost workers."""

import os
import signal
import time

import numpy as np
import pytest
import torch

from envs import make_env, suite_class
from envs.batched import EpisodeStart, WorkerLost
from envs.env_spec import EnvSpec
from envs.worker_pool import WorkerPoolEnv

SPEC = EnvSpec("metaworld", "reach-v3", suite_class("metaworld").default_obs_config(), max_steps=4)


@pytest.fixture(scope="module")
def pool():
    env = WorkerPoolEnv(SPEC, 2)
    yield env
    env.close()


@pytest.mark.slow
def test_reset_a_subset_step_all_as_tensors(pool):
    obs = pool.reset([0, 1], [EpisodeStart(0, 7), EpisodeStart(1, 8)])
    assert obs["point_cloud"].shape == (2, SPEC.obs.num_points, 3) and torch.is_tensor(obs["agent_pos"])
    first = obs["point_cloud"].clone()
    for t in range(SPEC.max_steps):
        out = pool.step(torch.full((2, 4), 0.5))
        assert out.done.tolist() == [t == SPEC.max_steps - 1] * 2 and out.success.dtype == torch.bool
    again = pool.reset([1], [EpisodeStart(5, 7)], record=[True])  # env 1 now runs seed 7: env 0's start
    torch.testing.assert_close(again["point_cloud"][1], first[0], rtol=0, atol=0)
    assert not torch.equal(again["point_cloud"][0], first[0])  # env 0 kept its moved state
    (rgb,) = pool.render_rgb([1])
    assert rgb.shape == (SPEC.obs.height, SPEC.obs.width, 3)


def test_an_episode_can_start_from_a_given_state(pool):
    env = make_env(SPEC.suite, SPEC.task, SPEC.obs)
    try:
        env.reset(3)
        for _ in range(3):
            moved = env.step(np.full(4, 0.7, np.float32)).obs
        state = env.get_sim_state()
    finally:
        env.close()
    obs = pool.reset([0], [EpisodeStart(0, 3, state)])
    np.testing.assert_allclose(obs["agent_pos"][0].numpy(), moved["agent_pos"], atol=1e-6)
    np.testing.assert_allclose(obs["point_cloud"][0].numpy(), moved["point_cloud"], atol=1e-4)
    plain = pool.reset([0], [EpisodeStart(0, 3)])  # the state is consumed: the next reset starts from the seed
    assert not np.allclose(plain["agent_pos"][0].numpy(), moved["agent_pos"], atol=1e-3)


@pytest.mark.slow
def test_a_killed_worker_is_reported_and_replaced(pool):
    pool.reset([0, 1], [EpisodeStart(0, 1), EpisodeStart(1, 2)])
    old = pool.worker_pids()
    os.kill(old[1], signal.SIGKILL)
    time.sleep(0.5)
    with pytest.raises(WorkerLost, match="lost while stepping"):
        pool.step(torch.zeros(2, 4))
    pool.restart()
    assert pool.restarts == 1 and set(pool.worker_pids()).isdisjoint(old)
    obs = pool.reset([0, 1], [EpisodeStart(0, 1), EpisodeStart(1, 2)])
    assert obs["point_cloud"].shape[0] == 2 and pool.step(torch.zeros(2, 4)).obs["agent_pos"].shape[0] == 2
