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

    def cloud_bodies(self, cloud: np.ndarray) -> np.ndarray:
        """The MuJoCo body id each point of `cloud` (an observation of the current state) lies on; -1: a pixel
        without a geom (a goal marker), -2: not a pixel of this state. Each sampled point is one camera pixel,
        so it is matched exactly to that pixel's segmentation label."""
        pts, geom = self.world_points()
        body = np.where(geom >= 0, self._sim.model.geom_bodyid[np.maximum(geom, 0)], -1)
        label = {p.tobytes(): b for p, b in zip(pts.astype(np.float32), body)}
        return np.array([label.get(p.tobytes(), -2) for p in np.asarray(cloud, dtype=np.float32)])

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
