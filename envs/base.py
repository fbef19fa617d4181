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
from typing import Any, Callable, ClassVar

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
    remove_outliers: bool = False  # Open3D statistical outlier removal after the crop (20 neighbours, 2 std)
    images: tuple[str, ...] = ()  # cameras whose RGB images (uint8, width x height) go beside the cloud: obs/images/<camera>
    # (ManiSkill's render_camera at its own size)

    def __post_init__(self) -> None:
        if self.num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {self.num_points}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"camera image must be at least 8x8, got {self.width}x{self.height}")
        # Normalise lists (from JSON) to tuples so configs compare equal.
        object.__setattr__(self, "crop_low", tuple(float(v) for v in self.crop_low))
        object.__setattr__(self, "crop_high", tuple(float(v) for v in self.crop_high))
        object.__setattr__(self, "images", tuple(str(c) for c in self.images))
        if len(set(self.images)) != len(self.images) or not all(self.images):
            raise ValueError(f"images must name distinct cameras, got {list(self.images)}")
        CropBox(self.crop_low, self.crop_high)  # validates the box


@dataclass
class StepResult:
    obs: dict[str, np.ndarray]
    reward: float
    success: bool
    info: dict[str, Any] = field(default_factory=dict)


# on_step(obs, sim_state, action, result): one executed step, with the observation and the
# simulator state from before the action. An episode-level expert calls it once per step.
StepCallback = Callable[[dict[str, np.ndarray], np.ndarray, np.ndarray, StepResult], None]


class ExpertFailed(StampError):
    """The expert gave up on this episode (no plan found, or longer than the step budget); the attempt fails."""


class PointCloudEnv(abc.ABC):
    """One task of one suite, observed as point clouds.

    The abstract methods below are the whole contract; MuJoCo suites build
    their clouds with `envs.mujoco_camera.MujocoDepthCamera`.
    """

    suite: ClassVar[str] = ""
    action_dim: int  # a class constant for most suites; ManiSkill sets it per task and control mode
    # ---- the suite's rules (read by evaluation and recloud, which know no suite by name) ----
    runs_to_limit: ClassVar[bool] = False  # evaluation episodes ignore success and run to their step limit
    # why a restored state does not give the observation it was recorded with ("": it does; datagen/recloud.py)
    cannot_reobserve: ClassVar[str] = ""
    # how far agent_pos and full_state of a restored state may lie from the recorded ones (0: bit for bit)
    reobserve_atol: ClassVar[float] = 0.0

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
    def expert_tasks(cls) -> list[str]:
        """The tasks that have an expert (all of them unless a suite says otherwise)."""
        return cls.task_names()

    @classmethod
    def check_expert(cls, task: str) -> None:
        """Refuse, listing those that have one, a task without an expert."""
        experts = cls.expert_tasks()
        if task not in experts:
            raise StampError(f"{cls.suite} task {task!r} has no expert to collect demos with. "
                             f"Tasks with an expert ({len(experts)}): {', '.join(experts)}")

    @classmethod
    @abc.abstractmethod
    def default_obs_config(cls, task: str | None = None) -> ObsConfig:
        """The documented default camera, resolution and workspace crop of this suite (for `task`)."""

    @classmethod
    def obs_presets(cls, task: str | None = None) -> dict[str, ObsConfig]:
        """Named observation settings (`--obs-preset`); "default" is `default_obs_config`."""
        return {"default": cls.default_obs_config(task)}

    @classmethod
    def default_max_steps(cls, task: str) -> int:
        """Steps per episode: fixed-length collection for per-step experts, the rollout budget for evaluation."""
        return 200

    @classmethod
    def evaluation_max_steps(cls, task: str, dataset: dict[str, Any], collect_max_steps: int) -> int:
        """The evaluation episode length of a dataset (its checkpoint's `dataset` entry): by default the collection's
        step budget."""
        return collect_max_steps

    @classmethod
    def check_env_options(cls, options: dict[str, Any]) -> dict[str, Any]:
        """The suite's own settings (`make_env`'s env_options), completed with defaults; unknown keys are refused."""
        if options:
            raise StampError(f"suite {cls.suite} takes no environment options, got {sorted(options)}")
        return {}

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
        """Apply one action (already clipped to `action_low`..`action_high`)."""

    @property
    def action_low(self) -> np.ndarray:
        return -np.ones(self.action_dim, dtype=np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.ones(self.action_dim, dtype=np.float32)

    def expert_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """A per-step expert's action for the current state, clipped to the action bounds."""
        raise StampError(f"{self.suite} has no per-step expert; its expert drives whole episodes (run_expert)")

    def run_expert(self, episode_seed: int, max_steps: int, on_step: StepCallback) -> None:
        """Run one whole expert episode from the variation of `episode_seed`, reporting each step.

        The default asks `expert_action` at every step for exactly `max_steps` steps; a suite whose
        expert plans whole episodes (ManiSkill's motion planners) overrides it, stops where its plan
        ends and raises `ExpertFailed` when it finds none.
        """
        obs = self.reset(episode_seed)
        for _ in range(max_steps):
            state = self.get_sim_state()
            action = self.expert_action(obs)
            result = self.step(action)
            on_step(obs, state, action, result)
            obs = result.obs

    @abc.abstractmethod
    def get_sim_state(self) -> np.ndarray:
        """Flat simulator state that `set_sim_state` restores exactly."""

    @abc.abstractmethod
    def set_sim_state(self, state: np.ndarray) -> None: ...

    def observe_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """The observation of a stored state, rendered without stepping (`datagen/recloud.py`): call it for an
        episode's states in order, after `reset_to` of that episode. Suites that cannot do so keep this refusal, and
        `cannot_reobserve` says why a recloud is refused; `reobserve_atol` says how closely the state part of the
        observation comes back (ManiSkill's, by kinematics: to float32 rounding)."""
        raise StampError(f"the {self.suite} adapter cannot render a stored simulator state ({self.cannot_reobserve}), so "
                         "its datasets cannot be reclouded; collect the dataset again with the new observation options")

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
