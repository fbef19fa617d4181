"""The gymnasium adapter and the worker-process vector env, on real MetaWorld."""

import multiprocessing as mp
import os

import numpy as np
import pytest

from envs import make_env, suite_class
from envs.env_spec import EnvSpec
from envs.gym_env import PointCloudGymEnv
from envs.worker_pool import WORKER_THREAD_VARS, make_vector_env, single_threaded_children
from stamp_ms.errors import StampError

SPEC = EnvSpec("metaworld", "reach-v3", suite_class("metaworld").default_obs_config(), max_steps=5)


def test_gym_adapter_matches_the_env_and_idles_after_the_last_step():
    env, raw = PointCloudGymEnv(SPEC), make_env(SPEC.suite, SPEC.task, SPEC.obs)
    try:
        obs, info = env.reset(seed=1234)
        np.testing.assert_array_equal(obs["point_cloud"], raw.reset(1234)["point_cloud"])
        assert env.observation_space.contains(obs) and info["success"] is False
        env.record_rgb = True
        for t in range(SPEC.max_steps):
            obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
            assert truncated == (t == SPEC.max_steps - 1) and not terminated
        assert info["rgb"].shape == (SPEC.obs.height, SPEC.obs.width, 3) and info["rgb"].dtype == np.uint8
        again = env.step(np.ones(4, np.float32))  # a vector env steps idle workers too
        assert again[4].get("idle") and np.array_equal(again[0]["point_cloud"], obs["point_cloud"])
        with pytest.raises(ValueError, match="episode seed"):
            env.reset()
    finally:
        env.close()
        raw.close()


@pytest.mark.slow
def test_vector_env_resets_only_the_masked_worker():
    vec = make_vector_env(SPEC, 2)
    try:
        obs, _ = vec.reset(seed=[7, 8])
        first = obs["point_cloud"].copy()
        for _ in range(3):
            obs, *_ = vec.step(np.full((2, 4), 0.5, np.float32))
        moved = obs["point_cloud"].copy()
        obs, _ = vec.reset(seed=[7, None], options={"reset_mask": np.array([True, False])})
        np.testing.assert_array_equal(obs["point_cloud"][0], first[0])  # same seed, same episode start
        np.testing.assert_array_equal(obs["point_cloud"][1], moved[1])  # untouched
    finally:
        vec.close()


def test_rollout_spec_errors_name_the_problem():
    with pytest.raises(StampError, match="suite 'isaac'.*available suites: adroit, maniskill, metaworld"):
        EnvSpec.from_config({**SPEC.to_dict(), "suite": "isaac"})
    with pytest.raises(StampError, match="does not say how its environment was built"):
        EnvSpec.from_config({"suite": "metaworld", "task": "reach-v3", "obs": {"num_points": 64}})


def _send_thread_vars(queue) -> None:
    queue.put({k: os.environ.get(k) for k in WORKER_THREAD_VARS})


def test_workers_start_single_threaded_and_the_parent_keeps_its_settings(monkeypatch):
    """A spawned worker sees one thread per math library, also where the parent has a pool size of its own (a study
    stage's); the parent's environment is left as it was."""
    for k in WORKER_THREAD_VARS:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    with single_threaded_children():
        worker = ctx.Process(target=_send_thread_vars, args=(queue,))
        worker.start()
    try:
        assert queue.get(timeout=120) == {k: "1" for k in WORKER_THREAD_VARS}
    finally:
        worker.join(timeout=30)
    assert "OMP_NUM_THREADS" not in os.environ and os.environ["MKL_NUM_THREADS"] == "3"
