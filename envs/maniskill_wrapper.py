"""Our point clouds for any ManiSkill env, CPU or GPU, as one gymnasium wrapper.

    env = PointCloudWrapper(gym.make("PickCube-v1", obs_mode="pointcloud", num_envs=256, sim_backend="physx_cuda"), num_points=1024)
    obs, _ = env.reset(seed=0)   # obs["point_cloud"] (256, 1024, 3), obs["agent_pos"] (256, 25): tensors on the sim device

    env = PointCloudWrapper.from_dataset("pick_cube.h5", num_envs=256)   # or a checkpoint: what the policy was trained on

The filtering is the ManiSkill adapter's (envs/maniskill_env.py): invalid pixels out, the table and
the ground out by segmentation, the crop box, then farthest-point sampling, here batched in torch
(`stamp_ms.pointcloud.batched_sampling`) so that hundreds of GPU envs never leave the device; on the CPU,
where Open3D is installed, row by row with Open3D as collection samples (and so, on any device, when the
clouds drop statistical outliers: Open3D's, on the CPU). So a CPU wrapper made `from_dataset` gives the
file's clouds exactly, and the GPU's equal them up to float32 ties (tested). With `rgb` each point's colour
comes along as `point_rgb` (E, N, 3) uint8. `agent_pos` is qpos, qvel
and the TCP pose, as in our datasets, so a policy trained on them reads this wrapper's output.
An env whose crop holds no point (an object knocked out of the camera's view) gets a zero cloud and
`num_padded` == N, which a cloud with any point never has: its episode cannot go on, one bad scene of
many does not stop the others (`cloud_empty`).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from envs.env_spec import EnvSpec
from envs.maniskill_env import (
    MANISKILL_CROP_HIGH,
    MANISKILL_CROP_LOW,
    agent_state,
    foreground,
    make_observed_env,
    segment_groups,
    spec_env_kwargs,
)
from stamp_ms.errors import StampError
from stamp_ms.pointcloud import CropBox, farthest_point_sample
from stamp_ms.pointcloud.batched_sampling import batched_farthest_point_sample, crop_mask
from stamp_ms.pointcloud.sampling import open3d_installed, remove_outliers


def cloud_empty(obs: dict[str, torch.Tensor], num_points: int) -> torch.Tensor:
    """(E,) bool: the envs whose crop held no point in this observation (their cloud is zeros)."""
    return obs["num_padded"] >= num_points


def sample_kept_points(xyz: torch.Tensor, keep: torch.Tensor, num_points: int,
                       outliers: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices (E, N) of each row's FPS sample of its kept points, and num_padded (E,) (N for a row with none).
    CPU tensors with Open3D installed: Open3D row by row, the datasets' own sampler (and faster than torch's loop
    at these sizes); otherwise the batched torch sampler on the tensors' device. `outliers`: Open3D's statistical
    outlier removal first, as collection's `--remove-outliers` (row by row on the CPU, whatever the device)."""
    if not outliers and (xyz.device.type != "cpu" or not open3d_installed()):
        return batched_farthest_point_sample(xyz, keep, num_points, allow_empty=True)
    pts, kept_rows = xyz.cpu().numpy(), keep.cpu().numpy()
    idx, padded = np.zeros((len(pts), num_points), np.int64), np.full(len(pts), num_points, np.int64)
    for e, row in enumerate(kept_rows):
        kept = np.flatnonzero(row)
        if outliers and len(kept):
            kept = kept[remove_outliers(pts[e, kept])]
        if len(kept):
            cloud = farthest_point_sample(pts[e, kept], num_points)
            idx[e], padded[e] = kept[cloud.indices], cloud.num_padded
    return torch.from_numpy(idx).to(xyz.device), torch.from_numpy(padded).to(xyz.device)


class PointCloudWrapper(gym.ObservationWrapper):
    """obs -> {"point_cloud": (E, N, 3), "agent_pos": (E, D_s), "num_padded": (E,)} on the simulator's device."""

    def __init__(self, env: gym.Env, num_points: int = 1024, crop: CropBox | None = None, rgb: bool = False,
                 remove_outliers: bool = False) -> None:
        super().__init__(env)
        if env.unwrapped.obs_mode != "pointcloud":
            raise ValueError(f"PointCloudWrapper needs gym.make(..., obs_mode='pointcloud'), got obs_mode={env.unwrapped.obs_mode!r}")
        self.num_points, self.rgb, self.remove_outliers = num_points, rgb, remove_outliers
        self.box = crop or CropBox(MANISKILL_CROP_LOW, MANISKILL_CROP_HIGH)
        self._background = segment_groups(env.unwrapped)[0]["background"]
        E, D = env.unwrapped.num_envs, int(agent_state(env.unwrapped.get_obs(), env.unwrapped).shape[-1])
        spaces = {
            "point_cloud": gym.spaces.Box(-np.inf, np.inf, (E, num_points, 3), np.float32),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (E, D), np.float32),
            "num_padded": gym.spaces.Box(0, num_points, (E,), np.int64),
        }
        if rgb:
            spaces["point_rgb"] = gym.spaces.Box(0, 255, (E, num_points, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)

    @classmethod
    def from_spec(cls, spec: EnvSpec, num_envs: int = 1, sim_backend: str | None = None, **make_kwargs: Any) -> "PointCloudWrapper":
        """A ManiSkill env observed as `spec` says: its task, camera, crop box, point count, robot and control mode.
        `sim_backend`: the spec's for one env, physx_cuda for more (ManiSkill's CPU simulation holds one);
        `make_kwargs` go on to `gym.make`."""
        if spec.suite != "maniskill":
            raise StampError(f"{spec.suite}/{spec.task} is not a ManiSkill task; PointCloudWrapper wraps ManiSkill envs")
        kwargs = spec_env_kwargs(spec, sim_backend or ("physx_cuda" if num_envs > 1 else None), num_envs)
        return cls(make_observed_env(spec.task, {**kwargs, **make_kwargs}), spec.obs.num_points, CropBox(spec.obs.crop_low, spec.obs.crop_high),
                   rgb=spec.obs.rgb, remove_outliers=spec.obs.remove_outliers)

    @classmethod
    def from_dataset(cls, path: str | os.PathLike, num_envs: int = 1, sim_backend: str | None = None,
                     **make_kwargs: Any) -> "PointCloudWrapper":
        """The env a dataset was collected in (or a checkpoint trained for), observed as the file was (`from_spec`)."""
        try:
            return cls.from_spec(EnvSpec.from_file(path), num_envs, sim_backend, **make_kwargs)
        except StampError as e:
            raise StampError(f"{path}: {e}") from e

    def observe_state(self, state: torch.Tensor | np.ndarray) -> dict[str, torch.Tensor]:
        """The observation of simulator states (E, D) (ManiSkill's flat `get_state()`, a dataset's `obs/full_state`),
        without stepping: a stored demo replayed through the wrapper."""
        sim = self.env.unwrapped
        sim.set_state(torch.as_tensor(state, dtype=torch.float32, device=sim.device).reshape(sim.num_envs, -1))
        return self.observation(sim.get_obs())

    def reset(self, **kwargs: Any):
        raw, info = self.env.reset(**kwargs)
        if info.get("reconfigure"):  # a rebuilt scene numbers its segments anew
            self._background = segment_groups(self.env.unwrapped)[0]["background"]
        return self.observation(raw), info

    def observation(self, raw: dict[str, Any]) -> dict[str, torch.Tensor]:
        self.last_raw_obs = raw  # ManiSkill's own observation (images of the same step)
        pc = raw["pointcloud"]
        xyz = pc["xyzw"][..., :3]
        keep = foreground(pc, self._background) & crop_mask(xyz, self.box)
        idx, padded = sample_kept_points(xyz, keep, self.num_points, self.remove_outliers)
        empty = cloud_empty({"num_padded": padded}, self.num_points)[:, None, None]
        gather = idx[..., None].expand(-1, -1, 3)
        obs = {"point_cloud": torch.where(empty, 0.0, xyz.gather(1, gather).float()),
               "agent_pos": agent_state(raw, self.env.unwrapped), "num_padded": padded}
        if self.rgb:
            obs["point_rgb"] = torch.where(empty, 0, pc["rgb"].gather(1, gather)).to(torch.uint8)
        return obs
