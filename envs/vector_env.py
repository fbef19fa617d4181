"""One environment as a gymnasium env, and many of them in worker processes.

`RolloutSpec` says which environment a policy was trained for (read from a
checkpoint's dataset metadata); `make_vector_env` starts `num_envs` copies in
spawned worker processes (gymnasium's `AsyncVectorEnv`), each building its own
simulator and renderer. Autoreset is off: the evaluation (through
`envs.batched.WorkerPoolEnv`) resets each environment itself with the seed of
the episode it hands it, so which worker runs an episode never changes the episode.
"""

from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode

from envs.base import ObsConfig
from envs.registry import make_env, suite_class
from stamp_ms.errors import StampError
from stamp_ms.worker_lifetime import children_ignore_interrupts


@dataclass(frozen=True)
class RolloutSpec:
    suite: str
    task: str
    obs: ObsConfig
    max_steps: int
    env_options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_collect_config(cls, config: dict[str, Any], source: str = "the checkpoint") -> "RolloutSpec":
        """From the collection config a dataset (and so every checkpoint trained on it) stores."""
        try:
            spec = cls(suite=config["suite"], task=config["task"], obs=ObsConfig(**config["obs"]), max_steps=int(config["max_steps"]),
                       env_options=dict(config.get("env_options", {})))
        except (KeyError, TypeError, ValueError) as e:
            raise StampError(f"{source} does not say how its environment was built ({type(e).__name__}: {e}); "
                             "was its dataset written by datagen/collect.py?") from e
        try:
            suite_class(spec.suite)
        except StampError as e:
            raise StampError(f"{source} was trained on suite {spec.suite!r}, which this install cannot run: {e}") from e
        return spec

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class PointCloudGymEnv(gym.Env):
    """One `PointCloudEnv` as a gymnasium env: obs = point_cloud (N, 3) + agent_pos (D_s,).

    `reset(seed=s)` starts the episode `s` selects (its task variation);
    `info["success"]` is the suite's success flag; the episode truncates at
    `max_steps`. Stepping an ended episode is a no-op that returns its last
    observation (a vector env steps every worker, also those with nothing left
    to run). With `record_rgb` set, `info["rgb"]` carries the camera image.
    A `start_state` set before a reset (a simulator state, as `get_sim_state`
    returns) is where that episode starts instead; the reset consumes it.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, spec: RolloutSpec) -> None:
        self.spec = spec
        self.env = make_env(spec.suite, spec.task, spec.obs, spec.env_options)
        obs = self.env.reset(0)
        self.observation_space = gym.spaces.Dict({
            "point_cloud": gym.spaces.Box(-np.inf, np.inf, obs["point_cloud"].shape, np.float32),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, obs["agent_pos"].shape, np.float32),
        })
        self.action_space = gym.spaces.Box(self.env.action_low, self.env.action_high, (self.env.action_dim,), np.float32)
        self.render_mode = "rgb_array"
        self.record_rgb = False
        self.start_state: np.ndarray | None = None
        self._t = 0
        self._ended = True
        self._last: dict[str, np.ndarray] = {}

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not np.isfinite(obs["point_cloud"]).all():
            raise StampError(f"{self.spec.suite}/{self.spec.task} produced a point cloud with NaN or inf at step {self._t}")
        self._last = {"point_cloud": obs["point_cloud"], "agent_pos": obs["agent_pos"]}
        return self._last

    def _info(self, success: bool) -> dict[str, Any]:
        info: dict[str, Any] = {"success": success, "step": self._t}
        if self.record_rgb:
            info["rgb"] = self.env.render_rgb()
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            raise ValueError("PointCloudGymEnv.reset needs the episode seed (it selects the task variation)")
        super().reset(seed=seed)
        self._t, self._ended = 0, False
        obs = self.env.reset(int(seed))
        if self.start_state is not None:
            obs = self.env.reset_to(self.env.episode_record(), np.asarray(self.start_state))
            self.start_state = None
        return self._obs(obs), self._info(False)

    def step(self, action: np.ndarray):
        if self._ended:
            return self._last, 0.0, False, True, {"success": False, "step": self._t, "idle": True}
        result = self.env.step(np.clip(action, self.env.action_low, self.env.action_high))
        self._t += 1
        self._ended = self._t >= self.spec.max_steps
        return self._obs(result.obs), result.reward, False, self._ended, self._info(result.success)

    def render(self) -> np.ndarray:
        return self.env.render_rgb()

    def close(self) -> None:
        self.env.close()


# Math-library thread pools a worker would otherwise size to every core of the machine (or to what the parent
# process was given: a study stage's OMP_NUM_THREADS is meant for the policy, not for each of its workers).
WORKER_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Processes spawned inside start with one thread per math library; the parent's environment is restored after.
    E workers with pools of C threads on C cores fight each other and the policy: on 2 cores with 2 workers,
    together with `stamp_ms.rollout.runner.threads_beside`, tiny STAMP's evaluation went from ~38 to ~50 env steps/s."""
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


def make_vector_env(spec: RolloutSpec, num_envs: int) -> AsyncVectorEnv:
    """`num_envs` spawned workers, each with its own simulator and renderer, single-threaded; autoreset disabled."""
    if num_envs < 1:
        raise StampError(f"--num-envs must be >= 1, got {num_envs}")
    fns = [functools.partial(PointCloudGymEnv, spec) for _ in range(num_envs)]
    with single_threaded_children():
        return QuietWorkersVectorEnv(fns, shared_memory=True, context="spawn", autoreset_mode=AutoresetMode.DISABLED)
