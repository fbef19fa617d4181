"""The interface every simulator adapter implements.

Observation dict (what datasets store and policies read):
  point_cloud (N, 3) float32   world-frame xyz, cropped and farthest-point sampled
  point_rgb   (N, 3) uint8     only with ObsConfig.rgb
  agent_pos   (D_s,) float32   proprioception only (no object or goal state)
  full_state  (D_f,) float32   the simulator's state vector, for state baselines and replay checks
An adapter also reports `num_padded` (points repeated because the crop held fewer than N).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from stamp_ms.errors import StampError
from stamp_ms.pointcloud import CameraPose, CropBox


@dataclass(frozen=True)
class ObsConfig:
    """How an observation is made; serialised into every dataset."""

    camera: str
    width: int = 128
    height: int = 128
    num_points: int = 1024
    crop_low: tuple[float, float, float] = (-1.0, -1.0, -1.0)
    crop_high: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rgb: bool = False

    def __post_init__(self) -> None:
        if self.num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {self.num_points}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"camera image must be at least 8x8, got {self.width}x{self.height}")
        # Normalise lists (from JSON) to tuples so configs compare equal.
        object.__setattr__(self, "crop_low", tuple(float(v) for v in self.crop_low))
        object.__setattr__(self, "crop_high", tuple(float(v) for v in self.crop_high))
        CropBox(self.crop_low, self.crop_high)  # validates the box


@dataclass
class StepResult:
    obs: dict[str, np.ndarray]
    reward: float
    success: bool
    info: dict[str, Any] = field(default_factory=dict)


class PointCloudEnv(abc.ABC):
    """One task of one suite, observed as point clouds.

    The abstract methods below are the whole contract; MuJoCo suites build
    their clouds with `envs.mujoco_camera.MujocoDepthCamera`.
    """

    suite: ClassVar[str] = ""
    action_dim: ClassVar[int]

    def __init__(self, task: str, obs_config: ObsConfig) -> None:
        self.task = task
        self.obs_config = obs_config

    # ---- task catalogue -------------------------------------------------
    @classmethod
    @abc.abstractmethod
    def task_names(cls) -> list[str]:
        """Every task name this suite accepts (canonical spelling)."""

    @classmethod
    def canonical_task(cls, name: str) -> str:
        """Accept a task name with or without its version suffix; unknown names list the valid ones."""
        names = cls.task_names()
        if name in names:
            return name
        matches = [n for n in names if n.rsplit("-v", 1)[0] == name]
        if len(matches) == 1:
            return matches[0]
        raise StampError(f"unknown {cls.suite} task {name!r}. Valid tasks ({len(names)}): {', '.join(names)}")

    @classmethod
    @abc.abstractmethod
    def default_obs_config(cls) -> ObsConfig:
        """The documented default camera, resolution and workspace crop of this suite."""

    # ---- episode control ------------------------------------------------
    @abc.abstractmethod
    def reset(self, episode_seed: int) -> dict[str, np.ndarray]:
        """Start the episode that `episode_seed` determines (its task variation); return the first obs."""

    @abc.abstractmethod
    def reset_to(self, record: dict[str, Any], initial_state: np.ndarray) -> dict[str, np.ndarray]:
        """Restart a recorded episode exactly: its variation (`episode_record()`), then its initial state."""

    @abc.abstractmethod
    def episode_record(self) -> dict[str, Any]:
        """JSON-able facts that reproduce the current episode's variation (with its initial sim state)."""

    @abc.abstractmethod
    def step(self, action: np.ndarray) -> StepResult:
        """Apply one action (already clipped to [-1, 1])."""

    @abc.abstractmethod
    def expert_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The suite's expert for the current state, clipped to [-1, 1]."""

    @abc.abstractmethod
    def get_sim_state(self) -> np.ndarray:
        """Flat simulator state that `set_sim_state` restores exactly."""

    @abc.abstractmethod
    def set_sim_state(self, state: np.ndarray) -> None: ...

    @abc.abstractmethod
    def camera_pose(self) -> CameraPose: ...

    @abc.abstractmethod
    def render_rgb(self) -> np.ndarray:
        """The observation camera's colour image (H, W, 3) uint8 of the current state, upright, for videos."""

    @abc.abstractmethod
    def env_args(self) -> dict[str, Any]:
        """robomimic-style `env_args`: how to rebuild this environment."""

    @property
    @abc.abstractmethod
    def expert_name(self) -> str: ...

    def close(self) -> None:
        """Free renderers and simulator handles."""

    def __enter__(self) -> "PointCloudEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
