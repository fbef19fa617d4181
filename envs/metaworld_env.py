"""MetaWorld v3 (all 50 tasks) with point-cloud observations and scripted experts.

An episode's variation is MetaWorld's `rand_vec` (initial object and goal
positions). Every episode seed gives a new variation (not one of MT1's 50
fixed ones), drawn the way MetaWorld's own task generator draws them: a
seeded reset with the vector unfrozen, so the task's rejection sampling (e.g.
coffee-pull keeps the mug away from the goal) accepts it; the accepted vector
is then frozen as a Task and set through MetaWorld's public `set_task`, the
same path a replay takes.
"""

from __future__ import annotations

import pickle
import warnings
from typing import Any

import gymnasium as gym
import metaworld  # noqa: F401  (registers Meta-World/* ids)
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.policies import ENV_POLICY_MAP

from envs.base import ObsConfig, StepResult
from envs.mujoco_camera import MujocoDepthCamera
from envs.mujoco_env import MujocoPointCloudEnv
from envs.registry import register_suite

# Upstream noise that says nothing about our data: MetaWorld's observation space has
# zero-width boxes, and its scripted policies warn about gains we clip anyway.
warnings.filterwarnings("ignore", message=".*Box observation space maximum and minimum values are equal.*")
warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high.*")

# The default box keeps what moves: the objects, the gripper and the arm above the table. It drops the
# table top (z = 0; 0.05 on the tables with a hole of hand-insert and sweep-into) and the 12 cm rim walls
# along its edges (inner faces at x = +-0.68, y = 0.22 and 0.98), as DP3 drops "static background elements
# like tables and floors". Objects lose a few pixels where they touch a wall (coffee machine ~13%, at the
# back wall). With the table gone, 128 x 128 leaves 350-1000 pixels in the box, fewer than 1,024 points,
# so the default image is 256 x 256 (1,400-4,000 pixels). docs/metaworld-crop.md measures both boxes.
METAWORLD_CROP_LOW = (-0.675, 0.225, 0.003)
METAWORLD_CROP_HIGH = (0.675, 0.978, 0.70)
RAISED_TABLE_TOP = {"hand-insert-v3": 0.05, "sweep-into-v3": 0.05}
METAWORLD_IMAGE_SIZE = 256
# The previous default, kept as `--obs-preset with-table`: the table top under the workspace stays in.
WITH_TABLE_CROP_LOW = (-0.65, 0.25, -0.02)
WITH_TABLE_CROP_HIGH = (0.65, 1.05, 0.70)


@register_suite("metaworld")
class MetaWorldEnv(MujocoPointCloudEnv):
    action_dim = 4

    def __init__(self, task: str, obs_config: ObsConfig) -> None:
        super().__init__(task, obs_config)
        self._env = gym.make("Meta-World/MT1", env_name=task, seed=0, disable_env_checker=True)
        self._env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        self._sim = self._env.unwrapped
        self._task_template = pickle.loads(self._env.get_wrapper_attr("tasks")[0].data)
        self._camera = MujocoDepthCamera(self._sim.model, obs_config)
        self._expert = ENV_POLICY_MAP[task]()
        self._last_state_obs: np.ndarray | None = None
        self._record: dict[str, Any] = {}

    # ---- catalogue ------------------------------------------------------
    @classmethod
    def task_names(cls) -> list[str]:
        return sorted(ALL_V3_ENVIRONMENTS)

    @classmethod
    def default_obs_config(cls, task: str | None = None) -> ObsConfig:
        x, y, z = METAWORLD_CROP_LOW
        z += RAISED_TABLE_TOP.get(cls.canonical_task(task) if task else "", 0.0)
        return ObsConfig(camera="corner2", width=METAWORLD_IMAGE_SIZE, height=METAWORLD_IMAGE_SIZE,
                         crop_low=(x, y, z), crop_high=METAWORLD_CROP_HIGH)

    @classmethod
    def obs_presets(cls, task: str | None = None) -> dict[str, ObsConfig]:
        with_table = ObsConfig(camera="corner2", crop_low=WITH_TABLE_CROP_LOW, crop_high=WITH_TABLE_CROP_HIGH)
        return {**super().obs_presets(task), "with-table": with_table}

    @property
    def expert_name(self) -> str:
        return f"metaworld.policies.{type(self._expert).__name__}"

    # ---- episodes -------------------------------------------------------
    def _set_variation(self, rand_vec: np.ndarray) -> None:
        data = dict(self._task_template, rand_vec=np.asarray(rand_vec, dtype=np.float64))
        self._sim.set_task(metaworld.Task(env_name=self.task, data=pickle.dumps(data)))

    def _draw_variation(self, episode_seed: int) -> np.ndarray:
        sim = self._sim
        sim._freeze_rand_vec = False
        sim.seeded_rand_vec = True
        sim.seed(int(episode_seed))
        sim.reset()
        return np.array(sim._last_rand_vec, dtype=np.float64)

    def reset(self, episode_seed: int) -> dict[str, np.ndarray]:
        rand_vec = self._draw_variation(episode_seed)
        self._record = {"episode_seed": int(episode_seed), "rand_vec": rand_vec.tolist()}
        self._set_variation(rand_vec)
        state_obs, _ = self._env.reset(seed=int(episode_seed))
        return self._observe(state_obs)

    def reset_to(self, record: dict[str, Any], initial_state: np.ndarray) -> dict[str, np.ndarray]:
        self._record = dict(record)
        self._set_variation(np.asarray(record["rand_vec"]))
        state_obs, _ = self._env.reset(seed=int(record["episode_seed"]))
        if np.array_equal(self.get_sim_state(), initial_state):
            return self._observe(state_obs)  # the variation alone reproduced the state, bit for bit
        # Otherwise force the stored state (an extra mj_forward perturbs the solver's warm start
        # at the 1e-14 level, so this path replays closely, not bit-exactly).
        self.set_sim_state(initial_state)
        # MetaWorld stacks the previous state into its observation; start it from this state.
        self._sim._prev_obs = self._sim._get_curr_obs_combined_no_goal()
        return self._observe(self._sim._get_obs())

    def episode_record(self) -> dict[str, Any]:
        return dict(self._record)

    def step(self, action: np.ndarray) -> StepResult:
        state_obs, reward, _terminated, _truncated, info = self._env.step(np.asarray(action, dtype=np.float64))
        return StepResult(self._observe(state_obs), float(reward), bool(info.get("success", 0.0)), info)

    def observe_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Restore `state` and observe it as a step would (`datagen/recloud.py`): the step ends with mj_forward, and
        its observation vector is clipped to `sawyer_observation_space`. The frame stack holds the previous call's
        state, hence the order: an episode's states one after another, after `reset_to`."""
        self.set_sim_state(state)
        space = self._sim.sawyer_observation_space
        return self._observe(np.clip(self._sim._get_obs(), space.low, space.high, dtype=np.float64))

    def expert_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.clip(self._expert.get_action(self._last_state_obs), -1.0, 1.0).astype(np.float32)

    # ---- observation ----------------------------------------------------
    def _agent_pos(self) -> np.ndarray:
        d = self._sim.data
        return np.concatenate(
            [self._sim.get_endeff_pos(), d.body("rightclaw").xpos, d.body("leftclaw").xpos]
        ).astype(np.float32)

    def env_args(self) -> dict[str, Any]:
        return {
            "env_name": self.task,
            "type": "metaworld",
            "env_kwargs": {"id": "Meta-World/MT1", "env_name": self.task, "mujoco_state_spec": "mjSTATE_INTEGRATION"},
        }

    def close(self) -> None:
        self._camera.close()
        self._env.close()
