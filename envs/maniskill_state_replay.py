"""ManiSkill's stored states observed E scenes at a time: one ManiSkill env with `num_envs` = E, clouds in torch.

A wave of E demos is reset to their seeds (each scene its own; rebuilt where the task varies its scene by
seed), then step t sets every scene to its demo's state t with ManiSkill's `set_state` and observes all of
them: the cloud through `PointCloudWrapper` (filtered and sampled in torch on the sim device, Open3D's
sampler on the CPU, as collection), proprioception, the full state, camera images. On `physx_cuda` one wave
of hundreds of demos costs about what one demo costs on the CPU; on `physx_cpu` (one scene per process) it is
the same code with E = 1, and its clouds equal the adapter's (tested).
"""

from __future__ import annotations

from typing import Any, Iterator, Sequence

import numpy as np
import torch

from envs.env_spec import EnvSpec
from envs.maniskill_env import camera_images, dataset_env_args, sensor_camera_pose, spec_env_kwargs, state_layout
from envs.maniskill_wrapper import PointCloudWrapper, cloud_empty
from envs.state_replay import StateReplay, StoredDemo, stack_frames, states_at, waves
from stamp_ms.devices import device_kind
from stamp_ms.errors import EmptyCloudError, PointCloudError, StampError
from stamp_ms.pointcloud import CameraPose


class ManiSkillStateReplay(StateReplay):
    """E scenes of one ManiSkill env observed as the spec says; `device` cpu is physx_cpu (E = 1), cuda[:K] physx_cuda[:K]."""

    def __init__(self, spec: EnvSpec, num_envs: int = 1, device: str = "cpu") -> None:
        gpu = device_kind(device) == "cuda"
        backend = f"physx_{device}" if gpu else "physx_cpu"
        render = {"render_backend": f"sapien_{device}"} if gpu and ":" in device else {}  # both on cuda:K
        self.spec, self.num_envs = spec, num_envs
        self.wrapper = PointCloudWrapper.from_spec(spec, num_envs, backend, **render)
        self.sim = self.wrapper.unwrapped
        self.state_layout = state_layout(self.sim)
        self.description = f"ManiSkill {backend}, {num_envs} scene{'s' * (num_envs > 1)} at a time"

    @classmethod
    def check(cls, num_envs: int, device: str) -> None:
        if num_envs > 1 and device_kind(device) != "cuda":
            raise StampError(f"--replay-envs {num_envs} needs ManiSkill's GPU simulation (--device cuda): its CPU "
                             "simulation holds one scene per process")

    def observe(self, demos: Sequence[StoredDemo]) -> Iterator[dict[str, np.ndarray]]:
        for wave in waves(demos, self.num_envs):
            self._reset([int(d.record["episode_seed"]) for d in wave])
            frames: list[list[dict[str, np.ndarray]]] = [[] for _ in wave]
            for t in range(max(len(d.states) for d in wave)):
                obs = self._observe(states_at(wave, t, self.num_envs))
                empty = cloud_empty(obs, self.wrapper.num_points)
                for e, demo in enumerate(wave):
                    if t < len(demo.states):
                        if empty[e]:
                            raise EmptyCloudError(f"the cloud of state {t} of the demo of seed {demo.record['episode_seed']} "
                                                  "is empty: the crop box holds no point. Check the camera and the crop box "
                                                  "(--crop-low/--crop-high).")
                        frames[e].append({k: v[e].copy() for k, v in obs.items()})  # copies: the batch can go
            yield from (stack_frames(rows) for rows in frames)

    def _reset(self, seeds: list[int]) -> None:
        """Every scene to its demo's seed (the last seed again for scenes beyond the wave). Several scenes are rebuilt for
        every wave: tasks that draw their objects' shapes by seed (PegInsertionSide, PickSingleYCB, ...) do so only when
        the scene is built, and ManiSkill builds them once when num_envs > 1; one scene is rebuilt where the task asks
        (`reconfiguration_freq`), as collection's reset."""
        seeds = seeds + [seeds[-1]] * (self.num_envs - len(seeds))
        options = {"reconfigure": True} if self.num_envs > 1 or self.sim.reconfiguration_freq != 0 else None
        self.wrapper.reset(seed=seeds if self.num_envs > 1 else seeds[0], options=options)

    def _observe(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """Every scene set to its row of `states` (E, D) and observed, as numpy arrays with the adapter's dtypes."""
        obs = self.wrapper.observe_state(states)
        raw = self.wrapper.last_raw_obs
        if not bool(torch.isfinite(obs["point_cloud"]).all()):
            raise PointCloudError("a replayed cloud has NaN/inf points: the depth image is invalid. Nothing was written "
                                  "for this wave's demos.")
        out = {"point_cloud": obs["point_cloud"].cpu().numpy().astype(np.float32),
               "agent_pos": obs["agent_pos"].cpu().numpy().astype(np.float32),
               "full_state": self.sim.get_state().cpu().numpy().astype(np.float32),
               "num_padded": obs["num_padded"].cpu().numpy().astype(np.int32)}
        if "point_rgb" in obs:
            out["point_rgb"] = obs["point_rgb"].cpu().numpy()
        for name in self.spec.obs.images:
            out[f"images/{name}"] = camera_images(self.sim, name, raw["pointcloud"], self.spec.obs)
        return out

    def env_args(self) -> dict[str, Any]:
        """The `env_args` of a dataset of these demos: the one-scene env of the spec, whatever this replay renders on."""
        return dataset_env_args(self.spec.task, spec_env_kwargs(self.spec), self.state_layout)

    def camera_pose(self) -> CameraPose:
        return sensor_camera_pose(self.sim, self.spec.obs)

    def close(self) -> None:
        self.wrapper.close()
