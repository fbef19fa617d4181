"""Our point clouds for any ManiSkill env, CPU or GPU, as one gymnasium wrapper.

    env = PointCloudWrapper(gym.make("PickCube-v1", obs_mode="pointcloud", num_envs=256, sim_backend="physx_cuda"), num_points=1024)
    obs, _ = env.reset(seed=0)   # obs["point_cloud"] (256, 1024, 3), obs["agent_pos"] (256, 25): tensors on the sim device

The filtering is the ManiSkill adapter's (envs/maniskill_env.py): invalid pixels out, the table and
the ground out by segmentation, the crop box, then farthest-point sampling, here batched in torch
(`stamp_ms.pointcloud.batched_sampling`) so that hundreds of GPU envs never leave the device. The
samples equal Open3D's for the same input up to float32 ties (tested). `agent_pos` is qpos, qvel
and the TCP pose, as in our datasets, so a policy trained on them reads this wrapper's output.
An env whose crop holds no point (an object knocked out of the camera's view) gets a zero cloud and
`num_padded` == N, which a cloud with any point never has: its episode cannot go on, one bad scene of
many does not stop the others (`cloud_empty`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from envs.maniskill_env import MANISKILL_CROP_HIGH, MANISKILL_CROP_LOW, agent_state, foreground, segment_groups
from stamp_ms.pointcloud import CropBox
from stamp_ms.pointcloud.batched_sampling import batched_farthest_point_sample, crop_mask


def cloud_empty(obs: dict[str, torch.Tensor], num_points: int) -> torch.Tensor:
    """(E,) bool: the envs whose crop held no point in this observation (their cloud is zeros)."""
    return obs["num_padded"] >= num_points


class PointCloudWrapper(gym.ObservationWrapper):
    """obs -> {"point_cloud": (E, N, 3), "agent_pos": (E, D_s), "num_padded": (E,)} on the simulator's device."""

    def __init__(self, env: gym.Env, num_points: int = 1024, crop: CropBox | None = None) -> None:
        super().__init__(env)
        if env.unwrapped.obs_mode != "pointcloud":
            raise ValueError(f"PointCloudWrapper needs gym.make(..., obs_mode='pointcloud'), got obs_mode={env.unwrapped.obs_mode!r}")
        self.num_points = num_points
        self.box = crop or CropBox(MANISKILL_CROP_LOW, MANISKILL_CROP_HIGH)
        self.last_raw_obs: dict[str, Any] = {}
        self._background = segment_groups(env.unwrapped)[0]["background"]
        E, D = env.unwrapped.num_envs, int(agent_state(env.unwrapped.get_obs(), env.unwrapped).shape[-1])
        self.observation_space = gym.spaces.Dict({
            "point_cloud": gym.spaces.Box(-np.inf, np.inf, (E, num_points, 3), np.float32),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (E, D), np.float32),
            "num_padded": gym.spaces.Box(0, num_points, (E,), np.int64),
        })

    def reset(self, **kwargs: Any):
        raw, info = self.env.reset(**kwargs)
        if info.get("reconfigure"):  # a rebuilt scene numbers its segments anew
            self._background = segment_groups(self.env.unwrapped)[0]["background"]
        return self.observation(raw), info

    def observation(self, raw: dict[str, Any]) -> dict[str, torch.Tensor]:
        self.last_raw_obs = raw
        pc = raw["pointcloud"]
        xyz = pc["xyzw"][..., :3]
        keep = foreground(pc, self._background) & crop_mask(xyz, self.box)
        idx, padded = batched_farthest_point_sample(xyz, keep, self.num_points, allow_empty=True)
        cloud = xyz.gather(1, idx[..., None].expand(-1, -1, 3)).float()
        cloud = torch.where(cloud_empty({"num_padded": padded}, self.num_points)[:, None, None], 0.0, cloud)
        return {"point_cloud": cloud, "agent_pos": agent_state(raw, self.env.unwrapped), "num_padded": padded}

    def camera_rgb(self, env_ids: Any, width: int, height: int) -> torch.Tensor:
        """(len(env_ids), H, W, 3) uint8: the (single) camera's colour image behind the last cloud."""
        rgb = self.last_raw_obs["pointcloud"]["rgb"][env_ids, : width * height]
        return rgb.reshape(-1, height, width, 3)
