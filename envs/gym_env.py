"""One `PointCloudEnv` as a gymnasium env: what each worker process of `envs.worker_pool` runs.

Its own module, without torch: a spawned worker imports this and its suite, not the pool's torch side (torch
takes ~2 s to import here). Spawn also re-runs the imports of the parent's main module, so workers of
`train/eval.py` still load torch; those of the test suite, or of a main module without torch, do not.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from envs.env_spec import EnvSpec
from stamp_ms.errors import EmptyCloudError, StampError


class PointCloudGymEnv(gym.Env):
    """One `PointCloudEnv` as a gymnasium env: obs = point_cloud (N, 3) + agent_pos (D_s,).

    `reset(seed=s)` starts the episode `s` selects (its task variation);
    `info["success"]` is the suite's success flag; the episode truncates at
    `max_steps`. Stepping an ended episode is a no-op that returns its last
    observation (a vector env steps every worker, also those with nothing left
    to run). With `record_rgb` set, `info["rgb"]` carries the camera image.
    A `start_state` set before a reset (a simulator state, as `get_sim_state`
    returns) is where that episode starts instead; the reset consumes it.
    A step whose crop holds no point (the scene left the camera's view) ends
    the episode as a failure with `info["cloud_lost"]`, returning the last
    cloud; an empty first cloud stays an error (the settings are wrong).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, spec: EnvSpec) -> None:
        self.spec = spec
        self.env = spec.make()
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
        try:
            result = self.env.step(np.clip(action, self.env.action_low, self.env.action_high))
        except EmptyCloudError:
            self._t += 1
            self._ended = True
            return self._last, 0.0, False, True, {"success": False, "step": self._t, "cloud_lost": True}
        self._t += 1
        self._ended = self._t >= self.spec.max_steps
        return self._obs(result.obs), result.reward, False, self._ended, self._info(result.success)

    def render(self) -> np.ndarray:
        return self.env.render_rgb()

    def close(self) -> None:
        self.env.close()
