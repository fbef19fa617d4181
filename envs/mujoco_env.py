"""What every MuJoCo suite shares: a depth camera over `self._sim`'s model and data, and the flat MuJoCo state.

A subclass sets `self._sim` (an object with `.model` and `.data`, e.g. a gymnasium MuJoCo env's
`unwrapped`) and `self._camera` (a `MujocoDepthCamera`), and says what `_agent_pos` is; the
observation, state, camera pose and video frames then come from here, the same for MetaWorld and Adroit.
"""

from __future__ import annotations

import abc
from typing import Any

import mujoco
import numpy as np

from envs.base import PointCloudEnv
from envs.mujoco_camera import MujocoDepthCamera
from envs.mujoco_state import get_state, set_state
from stamp_ms.pointcloud import CameraPose


class MujocoPointCloudEnv(PointCloudEnv):
    _sim: Any
    _camera: MujocoDepthCamera
    _last_state_obs: np.ndarray | None = None  # the env's own observation vector: what a state-based expert reads

    @abc.abstractmethod
    def _agent_pos(self) -> np.ndarray:
        """Proprioception of the current state (no object or goal state)."""

    def _observe(self, state_obs: np.ndarray) -> dict[str, np.ndarray]:
        self._last_state_obs = np.asarray(state_obs, dtype=np.float64)
        return self._camera.observation(self._sim.data, self._agent_pos(), self._last_state_obs)

    def world_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The uncropped back-projected cloud of the current state and each point's geom id (-1: none)."""
        return self._camera.labelled_points(self._sim.data)

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self._sim.model

    @property
    def mj_data(self) -> mujoco.MjData:
        return self._sim.data

    def get_sim_state(self) -> np.ndarray:
        return get_state(self._sim.model, self._sim.data)

    def set_sim_state(self, state: np.ndarray) -> None:
        set_state(self._sim.model, self._sim.data, state)

    def camera_pose(self) -> CameraPose:
        return self._camera.pose(self._sim.data)

    def render_rgb(self) -> np.ndarray:
        return self._camera.render_rgb(self._sim.data, upright=True, shadows=False)  # video frames: speed over looks
