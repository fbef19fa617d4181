"""One batched interface for rollouts: E environments stepped together, observations as (E, ...) tensors.

Collection, replay and inspect keep the single-env `PointCloudEnv`; evaluation speaks this one
protocol whatever runs underneath:
  - `envs.worker_pool.WorkerPoolEnv`: E worker processes (gymnasium's `AsyncVectorEnv` of `PointCloudGymEnv`),
    one simulator each: MetaWorld, Adroit, and ManiSkill on `physx_cpu` (which holds one env per process);
  - `envs.maniskill_batched.ManiSkillBatchedEnv`: one ManiSkill env with `num_envs` = E on
    `physx_cuda`, batched rendering, clouds sampled in torch on the GPU.
An episode is named by its `EpisodeStart` (index, seed, optionally a simulator state), never by
the env slot that runs it, so results do not depend on E. A lost worker process raises
`WorkerLost`; the runner then calls `restart()` and reruns the episodes that were in flight.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from stamp_ms.errors import StampError


@dataclass(frozen=True)
class EpisodeStart:
    index: int  # the episode's place in the evaluation (its row in the report)
    seed: int  # selects the task variation, as in collection
    state: np.ndarray | None = None  # a simulator state to start from instead (ManiSkill's flat `get_state()`)


@dataclass
class BatchStep:
    obs: dict[str, torch.Tensor]  # point_cloud (E, N, 3), agent_pos (E, D_s)
    reward: torch.Tensor  # (E,) float
    success: torch.Tensor  # (E,) bool: the task's success flag after this step
    done: torch.Tensor  # (E,) bool: the episode reached its step limit (worker processes also flag a lost cloud's end)
    cloud_lost: torch.Tensor  # (E,) bool: the crop held no point after this step (the scene left the camera's view):
    # the episode cannot go on and ends as a failure; its row of `obs` is not a cloud


class WorkerLost(StampError):
    """A worker process died or stopped answering; the episodes it ran must be rerun."""


class BatchedEnv(abc.ABC):
    """E environments of one task stepped together; every tensor lives on `device`."""

    num_envs: int
    device: torch.device
    action_low: torch.Tensor  # (D_a,)
    action_high: torch.Tensor
    partial_reset: bool = True  # False: all envs restart together (tasks that rebuild their scene on reset)
    description: str = ""  # what runs the envs, for reports
    restarts: int = 0  # lost workers replaced so far
    worker_processes: int = 0  # simulator processes that share the machine's cores with the policy

    @abc.abstractmethod
    def reset(self, env_ids: Sequence[int], starts: Sequence[EpisodeStart], record: Sequence[bool] | None = None) -> dict[str, torch.Tensor]:
        """Start episode `starts[k]` in env `env_ids[k]`; the others keep going. Returns every env's observation.
        `record[k]`: keep camera images of that episode for `render_rgb`."""

    @abc.abstractmethod
    def step(self, actions: torch.Tensor) -> BatchStep:
        """Step every env with actions (E, D_a); an env with no episode left ignores its row."""

    @abc.abstractmethod
    def render_rgb(self, env_ids: Sequence[int]) -> list[np.ndarray]:
        """The camera images (H, W, 3) uint8 of the last observation of `env_ids` (recorded envs only)."""

    def restart(self) -> None:
        """Replace lost workers (after `WorkerLost`); every env then needs a reset."""
        raise WorkerLost(f"{type(self).__name__} cannot restart its environments")

    @abc.abstractmethod
    def close(self) -> None: ...
