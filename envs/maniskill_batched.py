"""ManiSkill's own batched simulation as a `BatchedEnv`: E scenes in one process, tensors on the sim device.

On `physx_cuda` ManiSkill steps and renders hundreds of scenes at once; our `PointCloudWrapper`
turns its pixel clouds into sampled clouds on the same device, and ManiSkill's
`ManiSkillVectorEnv` (auto-reset off, terminations ignored) resets subsets with `env_idx`.

A GPU reset batch draws every scene's variation from the first env's seed, so a seed would no
longer name an episode. Instead each episode's initial state is made from its seed by a
single-env CPU reset (the same path collection takes) and set into its scene with ManiSkill's
`reset_to_env_states`: episode j is the same whatever E is, up to CPU/GPU physics differences.
Tasks that rebuild their scene on reset (`reconfiguration_freq` != 0) cannot reset a subset:
they run in waves of E episodes (`partial_reset` False), and the report says so.
"""

from __future__ import annotations

from typing import Sequence

import gymnasium as gym
import numpy as np
import torch
from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

from envs.batched import BatchedEnv, BatchStep, EpisodeStart
from envs.env_spec import EnvSpec
from envs.maniskill_env import ManiSkillEnv, render_camera_rgb
from envs.maniskill_wrapper import PointCloudWrapper, cloud_empty
from stamp_ms.errors import EmptyCloudError, StampError


class ManiSkillBatchedEnv(BatchedEnv):
    def __init__(self, spec: EnvSpec, num_envs: int, device: str | torch.device = "cuda", sim_backend: str | None = None) -> None:
        if spec.suite != "maniskill":
            raise StampError(f"ManiSkillBatchedEnv runs ManiSkill tasks, not suite {spec.suite!r}")
        opts = ManiSkillEnv.check_env_options(spec.env_options)
        backend = sim_backend or ("physx_cuda" if torch.device(device).type == "cuda" else opts["sim_backend"])
        if backend == "physx_cpu" and num_envs > 1:
            raise StampError("ManiSkill's CPU simulation holds one env per process: use --sim workers, or a CUDA device for the GPU simulation")
        robot = opts["robot_uids"] or ManiSkillEnv.default_robot(spec.task)
        self.spec, self.num_envs = spec, num_envs
        # initial states: a state-only single env on the CPU, reset by seed as in collection; built before the
        # GPU env, which switches SAPIEN's PhysX to GPU mode process-wide (this pairing awaits a GPU machine's check)
        self._seeder = gym.make(spec.task, obs_mode="state", num_envs=1, sim_backend="physx_cpu",
                                control_mode=opts["control_mode"], robot_uids=robot)
        self.wrapper = PointCloudWrapper.from_spec(spec, num_envs, backend)
        self.vec = ManiSkillVectorEnv(self.wrapper, auto_reset=False, ignore_terminations=True, record_metrics=False)
        sim = self.wrapper.unwrapped
        self.device = torch.device(sim.device)
        space = sim.single_action_space
        self.action_low = torch.as_tensor(space.low, dtype=torch.float32, device=self.device)
        self.action_high = torch.as_tensor(space.high, dtype=torch.float32, device=self.device)
        self.partial_reset = sim.reconfiguration_freq == 0
        self.description = f"ManiSkill {backend}, {num_envs} scenes in one process" + ("" if self.partial_reset else ", in waves")
        self._t = torch.zeros(num_envs, dtype=torch.long, device=self.device)

    def initial_state(self, seed: int) -> np.ndarray:
        """The simulator state episode `seed` starts from (ManiSkill's flat `get_state()`)."""
        self._seeder.reset(seed=int(seed))
        return self._seeder.unwrapped.get_state()[0].cpu().numpy()

    def reset(self, env_ids: Sequence[int], starts: Sequence[EpisodeStart], record: Sequence[bool] | None = None) -> dict[str, torch.Tensor]:
        states = np.stack([s.state if s.state is not None else self.initial_state(s.seed) for s in starts]).astype(np.float32)
        idx = torch.as_tensor(list(env_ids), dtype=torch.long, device=self.device)
        if not self.partial_reset and len(env_ids) != self.num_envs:
            raise StampError(f"{self.spec.task} rebuilds its scene on reset: reset all {self.num_envs} envs together")
        obs, _ = self.vec.reset(options={"env_idx": idx, "reset_to_env_states": {"env_states": torch.as_tensor(states, device=self.device)}})
        empty = cloud_empty(obs, self.wrapper.num_points)[idx]
        if bool(empty.any()):
            seeds = [s.seed for s, e in zip(starts, empty.tolist()) if e]
            raise EmptyCloudError(f"the first cloud of episode seed(s) {seeds} is empty: the crop box holds no point at the "
                                  "start. Check the camera and the crop box (--crop-low/--crop-high) of the dataset.")
        self._t[idx] = 0
        return obs

    def step(self, actions: torch.Tensor) -> BatchStep:
        obs, reward, _terminated, _truncated, info = self.vec.step(actions.to(self.device))
        self._t += 1
        success = info["success"] if "success" in info else torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        return BatchStep(obs, torch.as_tensor(reward, device=self.device).float().reshape(-1), success.bool().reshape(-1),
                         self._t >= self.spec.max_steps, cloud_empty(obs, self.wrapper.num_points))

    def render_rgb(self, env_ids: Sequence[int]) -> list[np.ndarray]:
        return list(render_camera_rgb(self.wrapper.unwrapped, env_ids))  # only recorded episodes ask

    def close(self) -> None:
        self._seeder.close()
        self.vec.close()
