"""`PointCloudWrapper.from_dataset`: a ManiSkill env observed as a collected file was, so a policy trained on our files
sees in the user's own loop what it saw in training."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from envs.maniskill_env import foreground
from envs.maniskill_wrapper import PointCloudWrapper
from stamp_ms.data.hdf5_format import demo_keys, open_dataset, read_episode
from stamp_ms.errors import StampError
from stamp_ms.pointcloud.batched_sampling import batched_farthest_point_sample, crop_mask

pytestmark = pytest.mark.slow  # collects a ManiSkill dataset: `make test-fast` leaves it out


def test_a_demo_replayed_through_the_wrapper_gives_the_files_clouds(maniskill_dataset):
    data, _ = maniskill_dataset
    with open_dataset(data) as f:
        ep = read_episode(f["data"][demo_keys(f)[0]])
    env = PointCloudWrapper.from_dataset(data)
    try:
        assert env.num_points == ep.obs["point_cloud"].shape[1]
        env.reset(seed=int(ep.attrs["seed"]))
        for t in range(0, ep.num_samples, 7):
            obs = env.observe_state(ep.obs["full_state"][t][None])
            np.testing.assert_array_equal(obs["point_cloud"][0].numpy(), ep.obs["point_cloud"][t])  # Open3D, as collection
            np.testing.assert_allclose(obs["agent_pos"][0].numpy(), ep.obs["agent_pos"][t], atol=1e-6)
        # the GPU path's torch sampler on the same pixels: the same points up to float32 ties
        raw = env.unwrapped.get_obs()
        xyz = raw["pointcloud"]["xyzw"][..., :3]
        idx, _ = batched_farthest_point_sample(xyz, foreground(raw["pointcloud"], env._background) & crop_mask(xyz, env.box), env.num_points)
        ours = {tuple(p) for p in np.round(xyz[0, idx[0]].numpy(), 4)}
        assert len(ours & {tuple(p) for p in np.round(obs["point_cloud"][0].numpy(), 4)}) >= 0.99 * env.num_points
    finally:
        env.close()


def test_a_default_wrapper_sees_other_clouds_and_from_dataset_refuses_what_it_cannot_match(maniskill_dataset, reach_dataset):
    data, _ = maniskill_dataset
    with open_dataset(data) as f:
        ep = read_episode(f["data"][demo_keys(f)[0]])
    n = ep.obs["point_cloud"].shape[1]
    plain = PointCloudWrapper(gym.make("PickCube-v1", obs_mode="pointcloud", num_envs=1, sim_backend="physx_cpu"), n)
    try:
        plain.reset(seed=int(ep.attrs["seed"]))
        obs = plain.observe_state(torch.as_tensor(ep.obs["full_state"][0][None]))
        same = {tuple(p) for p in np.round(obs["point_cloud"][0].numpy(), 4)} & {tuple(p) for p in np.round(ep.obs["point_cloud"][0], 4)}
        assert len(same) < 0.5 * n  # ManiSkill's base camera: why from_dataset exists
    finally:
        plain.close()
    with pytest.raises(StampError, match="reach.h5: metaworld/reach-v3 is not a ManiSkill task; PointCloudWrapper wraps ManiSkill envs"):
        PointCloudWrapper.from_dataset(reach_dataset[0])
