"""E environments in E worker processes: the `BatchedEnv` of MetaWorld, Adroit and ManiSkill on `physx_cpu`.

`make_vector_env` starts `num_envs` copies of one `PointCloudGymEnv` (a `PointCloudEnv` as a gymnasium env) in
spawned worker processes (gymnasium's `AsyncVectorEnv`), each building its own simulator and renderer.
`WorkerPoolEnv` speaks the batched protocol over them: numpy at the pipes, torch outside. Autoreset is off: the
pool resets each environment itself with the seed of the episode it hands it, so which worker runs an episode
never changes the episode. A lost worker raises `WorkerLost`; `restart()` replaces the whole pool.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing as mp
import os
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from gymnasium.vector import AsyncVectorEnv, AutoresetMode

from envs.batched import BatchedEnv, BatchStep, EpisodeStart, WorkerLost
from envs.env_spec import EnvSpec
from envs.gym_env import PointCloudGymEnv
from stamp_ms.errors import StampError
from stamp_ms.worker_lifetime import children_ignore_interrupts

# Math-library thread pools a worker would otherwise size to every core of the machine (or to what the parent
# process was given: a study stage's OMP_NUM_THREADS is meant for the policy, not for each of its workers).
WORKER_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Processes spawned inside start with one thread per math library; the parent's environment is restored after.
    E workers with pools of C threads on C cores fight each other and the policy: on 2 cores with 2 workers,
    together with `train.rollout.thread_placement.threads_beside`, tiny STAMP's evaluation went from ~38 to ~50 env steps/s."""
    saved = {k: os.environ.get(k) for k in WORKER_THREAD_VARS}
    os.environ.update({k: "1" for k in WORKER_THREAD_VARS})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class QuietWorkersVectorEnv(AsyncVectorEnv):
    """gymnasium's AsyncVectorEnv whose workers never see Ctrl-C (`children_ignore_interrupts`): the evaluation
    reports it once and closes them, instead of each worker printing a traceback. The parent hears Ctrl-C again as
    soon as the workers are started, before it waits for them to be ready."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._held = children_ignore_interrupts()
        self._held.__enter__()
        try:
            super().__init__(*args, **kwargs)
        finally:
            self._release()

    def _release(self) -> None:
        if self._held is not None:
            self._held.__exit__(None, None, None)
            self._held = None

    def _check_spaces(self) -> None:  # AsyncVectorEnv.__init__ calls this once every worker has started
        self._release()
        super()._check_spaces()


def make_vector_env(spec: EnvSpec, num_envs: int) -> AsyncVectorEnv:
    """`num_envs` spawned workers, each with its own simulator and renderer, single-threaded; autoreset disabled."""
    if num_envs < 1:
        raise StampError(f"--num-envs must be >= 1, got {num_envs}")
    fns = [functools.partial(PointCloudGymEnv, spec) for _ in range(num_envs)]
    with single_threaded_children():
        return QuietWorkersVectorEnv(fns, shared_memory=True, context="spawn", autoreset_mode=AutoresetMode.DISABLED)


# What a dead or hung worker looks like from the parent's side of AsyncVectorEnv's pipes.
_LOST = (EOFError, ConnectionError, BrokenPipeError, mp.TimeoutError)


class WorkerPoolEnv(BatchedEnv):
    """E spawned worker processes, one `PointCloudGymEnv` each; numpy at the pipes, torch outside."""

    def __init__(self, spec: EnvSpec, num_envs: int, step_timeout_s: float = 300.0) -> None:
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
        lost = np.asarray(info.get("cloud_lost", np.zeros(self.num_envs)), dtype=bool) & np.asarray(info.get("_cloud_lost", True))
        return BatchStep(self._tensors(obs), torch.as_tensor(reward, dtype=torch.float32),
                         torch.as_tensor(np.asarray(info["success"], dtype=bool)), torch.as_tensor(truncated, dtype=torch.bool),
                         torch.as_tensor(lost))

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
