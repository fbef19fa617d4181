"""ManiSkill's batched env path (GPU simulation on CUDA) and the point-cloud wrapper, run here on physx_cpu with one scene.

On a CUDA machine the same code runs E scenes on physx_cuda (bench/gpu_check.sh); here the CPU backend
holds one, which still exercises every line: states from seeds, `reset_to_env_states`, torch sampling.
"""

import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from envs import make_env, suite_class
from envs.batched import EpisodeStart
from envs.env_spec import EnvSpec
from envs.maniskill_batched import ManiSkillBatchedEnv
from envs.maniskill_wrapper import PointCloudWrapper
from stamp_ms.errors import EmptyCloudError, StampError
from stamp_ms.pointcloud import CropBox
from tests.conftest import REPO

TASK = "PickCube-v1"
SPEC = EnvSpec("maniskill", TASK, suite_class("maniskill").default_obs_config(TASK), max_steps=3)


@pytest.fixture(scope="module")
def envs():
    batched, single = ManiSkillBatchedEnv(SPEC, 1, device="cpu"), make_env("maniskill", TASK, SPEC.obs)
    yield batched, single
    batched.close()
    single.close()


@pytest.mark.slow
def test_an_episode_starts_where_collection_starts_it(envs):
    batched, single = envs
    for seed in (11, 12):
        ref = single.reset(seed)
        obs = batched.reset([0], [EpisodeStart(0, seed)])
        np.testing.assert_allclose(batched.wrapper.unwrapped.get_state()[0].numpy(), single.get_sim_state(), atol=1e-6)
        np.testing.assert_array_equal(obs["agent_pos"][0].numpy(), ref["agent_pos"])
        ours = {tuple(p) for p in np.round(obs["point_cloud"][0].numpy(), 4)}
        theirs = {tuple(p) for p in np.round(ref["point_cloud"], 4)}
        assert len(ours & theirs) >= 0.99 * len(theirs)  # torch FPS = Open3D's up to float32 ties


def test_steps_run_to_the_limit_with_tensors(envs):
    batched, single = envs
    batched.reset([0], [EpisodeStart(0, 5)])
    for t in range(SPEC.max_steps):
        out = batched.step(torch.zeros(1, single.action_dim))
        assert out.done.tolist() == [t == SPEC.max_steps - 1] and out.reward.shape == (1,) and out.success.dtype == torch.bool
    (rgb,) = batched.render_rgb([0])
    assert rgb.shape == (512, 512, 3) and rgb.dtype == np.uint8  # ManiSkill's render camera, not the cloud's 128 px
    assert batched.partial_reset and "physx_cpu" in batched.description


def test_a_crop_that_empties_mid_episode_flags_the_env_and_an_empty_start_is_an_error(envs):
    batched, single = envs
    box = batched.wrapper.box
    batched.reset([0], [EpisodeStart(0, 5)])
    out = batched.step(torch.zeros(1, single.action_dim))
    assert out.cloud_lost.tolist() == [False]
    try:
        batched.wrapper.box = CropBox((5.0, 5.0, 5.0), (6.0, 6.0, 6.0))  # the scene has left this box
        out = batched.step(torch.zeros(1, single.action_dim))
        assert out.cloud_lost.tolist() == [True] and out.obs["num_padded"].tolist() == [SPEC.obs.num_points]
        assert not out.obs["point_cloud"].any()  # a zero cloud, not points from outside the box
        with pytest.raises(EmptyCloudError, match=r"episode seed\(s\) \[6\] is empty.*crop box"):
            batched.reset([0], [EpisodeStart(0, 6)])
    finally:
        batched.wrapper.box = box


def test_cpu_simulation_holds_one_scene_per_process():
    with pytest.raises(StampError, match="one env per process"):
        ManiSkillBatchedEnv(SPEC, 2, device="cpu")


def test_wrapper_readme_example_and_its_guard(capsys):
    """The README's lines for ManiSkill users run as written (CPU backend here)."""
    readme = (Path(REPO) / "README.md").read_text().split("### Our point clouds in your own ManiSkill loop", 1)[1]
    code = re.findall(r"```python\n(.*?)```", readme, re.S)[0]
    scope = {}
    exec(code, scope)
    env = scope["env"]
    try:
        assert "torch.Size([1, 1024, 3]) torch.Size([1, 25])" in capsys.readouterr().out
        obs, *_ = env.step(env.action_space.sample())
        assert obs["point_cloud"].shape == (1, 1024, 3) and (obs["point_cloud"][0, :, 2] > 0).all()  # no table top, no ground
        assert env.observation_space["point_cloud"].shape == (1, 1024, 3) and obs["num_padded"].shape == (1,)
    finally:
        env.close()
    with pytest.raises(ValueError, match="obs_mode='pointcloud'"):
        PointCloudWrapper(gym.make(TASK, obs_mode="state", num_envs=1, sim_backend="physx_cpu"))
