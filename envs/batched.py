"""One batched interface for rollouts: E environments stepped together, observations as (E, ...) tensors.

Collection, replay and inspect keep the single-env `PointCloudEnv`; evaluation speaks this one
protocol whatever runs underneath:
  - `WorkerPoolEnv`: E worker processes (gymnasium's `AsyncVectorEnv` of `PointCloudGymEnv`),
    one simulator each: MetaWorld, and ManiSkill on `physx_cpu` (which holds one env per process);
  - `envs.maniskill_batched.ManiSkillBatchedEnv`: one ManiSkill env with `num_envs` = E on
    `physx_cuda`, batched rendering, clouds sampled in torch on the GPU.
An episode is named by its `EpisodeStart` (index, seed, optionally a simulator state), never by
the env slot that runs it, so results do not depend on E. A lost worker process raises
`WorkerLost`; the runner then calls `restart()` and reruns the episodes that were in flight.
"""

from __future__ import annotations

import abc
import multiprocessing as mp
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from gymnasium.vector import AsyncVectorEnv

from envs.vector_env import RolloutSpec, make_vector_env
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
    done: torch.Tensor  # (E,) bool: the episode reached its step limit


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


# What a dead or hung worker looks like from the parent's side of AsyncVectorEnv's pipes.
_LOST = (EOFError, ConnectionError, BrokenPipeError, mp.TimeoutError)


class WorkerPoolEnv(BatchedEnv):
    """E spawned worker processes, one `PointCloudGymEnv` each; numpy at the pipes, torch outside."""

    def __init__(self, spec: RolloutSpec, num_envs: int, step_timeout_s: float = 300.0) -> None:
        self.spec, self.num_envs, self.step_timeout_s = spec, num_envs, step_timeout_s
        self.worker_processes = num_envs
        self.device = torch.device("cpu")
        self.description = f"{num_envs} worker process(es), one {spec.suite} simulator each"
        self._vec = self._start()
        space = self._vec.single_action_space
        self.action_low, self.action_high = torch.as_tensor(space.low), torch.as_tensor(space.high)
        self._obs: dict[str, np.ndarray] | None = None
        self._rgb: list[np.ndarray | None] = [None] * num_envs

    def _start(self) -> AsyncVectorEnv:
        return make_vector_env(self.spec, self.num_envs)

    def _tensors(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        self._obs = obs
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in obs.items()}

    def _keep_rgb(self, info: dict[str, Any]) -> None:
        if "rgb" in info:
            for e in np.flatnonzero(info.get("_rgb", np.ones(self.num_envs, bool))):
                self._rgb[e] = info["rgb"][e]

    def reset(self, env_ids: Sequence[int], starts: Sequence[EpisodeStart], record: Sequence[bool] | None = None) -> dict[str, torch.Tensor]:
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[list(env_ids)] = True
        seeds: list[int | None] = [None] * self.num_envs
        states: list[np.ndarray | None] = [None] * self.num_envs
        flags = [False] * self.num_envs
        for k, (e, s) in enumerate(zip(env_ids, starts)):
            seeds[e], states[e], flags[e] = int(s.seed), s.state, bool(record[k]) if record is not None else False
        try:
            self._vec.set_attr("record_rgb", flags)
            if any(s is not None for s in states):
                self._vec.set_attr("start_state", states)
            self._vec.reset_async(seed=seeds, options={"reset_mask": mask})
            obs, info = self._vec.reset_wait(timeout=self.step_timeout_s)
        except _LOST as e:
            raise WorkerLost(f"a worker was lost while resetting ({type(e).__name__})") from e
        self._keep_rgb(info)
        return self._tensors(obs)

    def step(self, actions: torch.Tensor) -> BatchStep:
        try:
            self._vec.step_async(actions.detach().cpu().numpy())
            obs, reward, _terminated, truncated, info = self._vec.step_wait(timeout=self.step_timeout_s)
        except _LOST as e:
            raise WorkerLost(f"a worker was lost while stepping ({type(e).__name__}: {e or 'no answer'})") from e
        self._keep_rgb(info)
        return BatchStep(self._tensors(obs), torch.as_tensor(reward, dtype=torch.float32),
                         torch.as_tensor(np.asarray(info["success"], dtype=bool)), torch.as_tensor(truncated, dtype=torch.bool))

    def render_rgb(self, env_ids: Sequence[int]) -> list[np.ndarray]:
        return [self._rgb[e] for e in env_ids]

    def _discard(self) -> None:
        """Stop every worker of a pool that lost one, asking them nothing: gymnasium's close first waits for the pending
        step (EOFError from the dead worker, again at garbage collection), and a live worker whose pipe closes before
        it is stopped prints its own traceback. Terminate, then close the pipes, then mark the pool closed."""
        for proc in self._vec.processes:
            if proc.is_alive():
                proc.terminate()
        for proc in self._vec.processes:
            proc.join(timeout=30)
        for pipe in self._vec.parent_pipes:
            if pipe is not None:
                pipe.close()
        self._vec.closed = True

    def restart(self) -> None:
        """Terminate every worker (the pipes of a pool with a dead member are not reusable) and start afresh."""
        self._discard()
        self.restarts += 1
        self._vec = self._start()
        self._rgb = [None] * self.num_envs

    def worker_pids(self) -> list[int]:
        return [p.pid for p in self._vec.processes]

    def close(self) -> None:
        if any(not p.is_alive() for p in self._vec.processes):  # a pool with a dead worker cannot close politely
            self._discard()
            return
        try:
            self._vec.close()
        except _LOST:
            self._discard()


def make_batched_env(spec: RolloutSpec, num_envs: int, sim: str = "auto", device: str | torch.device = "cpu") -> BatchedEnv:
    """`sim`: `workers` (one process per env), `gpu` (ManiSkill's GPU simulation) or `auto` (GPU for ManiSkill on CUDA)."""
    cuda = torch.device(device).type == "cuda"
    if sim not in ("auto", "workers", "gpu"):
        raise StampError(f"--sim must be auto, workers or gpu, got {sim!r}")
    if sim == "auto":
        sim = "gpu" if spec.suite == "maniskill" and cuda else "workers"
    if sim == "workers":
        return WorkerPoolEnv(spec, num_envs)
    if spec.suite != "maniskill":
        raise StampError(f"--sim gpu runs ManiSkill's GPU simulation; suite {spec.suite!r} runs in worker processes (--sim workers)")
    from envs.maniskill_batched import ManiSkillBatchedEnv  # imports ManiSkill: only when asked for

    return ManiSkillBatchedEnv(spec, num_envs, device=device)
