"""Adroit dexterous-hand tasks (gymnasium-robotics v1) with point-cloud observations and DAPG experts.

An episode's variation is what the env's `reset(seed=...)` draws (the door's
place, the nail board's height, the pen's goal orientation, the ball and its
target); the seed alone reproduces it, and the drawn model parameters are also
recorded, so a replay can force them with the initial state if a reset ever
stops reproducing it bit for bit.
"""

from __future__ import annotations

from typing import Any

import farama_notifications

# gymnasium-robotics prints at import (to stderr, not as a warning) that the v1 dense rewards changed
# in 1.2.1. We store that reward, but success (`info["success"]`, the goal test) is unchanged, so the
# notice says nothing about our data: drop just that notice before the import shows it.
_notices = farama_notifications.notifications.get("gymnasium_robotics", {})
for _version in [v for v, msg in _notices.items() if "reward functions were updated in v1.2.1" in msg]:
    del _notices[_version]

import gymnasium as gym
import gymnasium_robotics
import numpy as np

from envs.adroit_expert import DapgPolicy, weights_file, weights_location
from envs.base import ObsConfig, StepResult
from envs.mujoco_camera import MujocoDepthCamera
from envs.mujoco_env import MujocoPointCloudEnv
from envs.registry import register_suite
from stamp_ms.errors import StampError

gym.register_envs(gymnasium_robotics)

ENV_IDS = {
    "door": "AdroitHandDoor-v1",
    "hammer": "AdroitHandHammer-v1",
    "pen": "AdroitHandPen-v1",
    "relocate": "AdroitHandRelocate-v1",
}
# DP3's Adroit task configs run door, hammer and pen for max_steps 300; it has no relocate config,
# so relocate keeps gymnasium-robotics' registered limit.
MAX_STEPS = {"door": 300, "hammer": 300, "pen": 300, "relocate": 200}

# The model parameters each reset draws. These are also exactly the keys `set_env_state` accepts:
# gymnasium-robotics 1.4.2's `get_env_state` returns more for hammer (target_pos) and relocate
# (hand_qpos, palm_pos), and `set_env_state` asserts on those extra keys.
VARIATION_KEYS = {
    "door": ("door_body_pos",),
    "hammer": ("board_pos",),
    "pen": ("desired_orien",),
    "relocate": ("obj_pos", "target_pos"),
}

# agent_pos: the 24 joints of the hand itself (wrist and fingers), as DP3's Adroit env feeds its
# policies; the arm's slide/hinge joints (door 4, hammer 2, relocate 6) are left out as there.
HAND_JOINT_PREFIXES = ("WRJ", "FFJ", "MFJ", "RFJ", "LFJ", "THJ")

# The XMLs' "fixed" camera (0, -0.7, 0.7), 45 degrees down onto the table: at 128x128 it puts about 4x
# the pixels of "vil_camera" (twice as far) on the hand and the object. DP3's "top" camera is not in these XMLs.
CAMERAS = {"door": "fixed", "hammer": "fixed", "pen": "fixed", "relocate": "fixed"}
# The table top is z = 0 and the table spans |x|, |y| < 0.45; everything that is not table lies above it,
# and the walls and floor of the world are outside |x|, |y| < 0.5. So each box is the task's workspace
# above z = 1 cm: the hand, the arm's reach and the object (with relocate's and pen's goal markers).
CROPS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "door": ((-0.5, -0.5, 0.01), (0.5, 0.5, 0.7)),
    "hammer": ((-0.45, -0.5, 0.01), (0.45, 0.45, 0.6)),
    "pen": ((-0.45, -0.5, 0.01), (0.45, 0.45, 0.6)),
    "relocate": ((-0.45, -0.5, 0.01), (0.45, 0.45, 0.6)),
}


@register_suite("adroit")
class AdroitEnv(MujocoPointCloudEnv):
    # An episode ends at its first success, as MetaWorld's: DP3's Adroit runner counts success at any step, so the
    # rate is the same and the steps after it are saved.
    runs_to_limit = False
    cannot_reobserve = ("the step (gymnasium's MuJoCo step, 5 physics substeps, no mj_forward after them) observes the "
                        "body positions of the last substep, which the stored per-step states do not hold")

    def __init__(self, task: str, obs_config: ObsConfig, expert_weights: str, expert_noise: float) -> None:
        super().__init__(task, obs_config)
        self._sim = gym.make(ENV_IDS[task], disable_env_checker=True).unwrapped  # no TimeLimit: collection sets the length
        m = self._sim.model
        self.action_dim = int(m.nu)
        self._hand_qpos = np.array([m.jnt_qposadr[j] for j in range(m.njnt) if m.joint(j).name.startswith(HAND_JOINT_PREFIXES)])
        self._camera = MujocoDepthCamera(m, obs_config)
        self._weights, self._noise = expert_weights, expert_noise
        self._expert: DapgPolicy | None = None  # read on first use: evaluating a policy never needs the weights
        self._rng = np.random.default_rng(0)
        self._last_state_obs: np.ndarray | None = None
        self._record: dict[str, Any] = {}

    # ---- catalogue ------------------------------------------------------
    @classmethod
    def task_names(cls) -> list[str]:
        return sorted(ENV_IDS)

    @classmethod
    def default_obs_config(cls, task: str | None = None) -> ObsConfig:
        low, high = CROPS[task or "door"]
        return ObsConfig(camera=CAMERAS[task or "door"], crop_low=low, crop_high=high)

    @classmethod
    def default_max_steps(cls, task: str) -> int:
        return MAX_STEPS[task]

    @classmethod
    def check_env_options(cls, options: dict[str, Any]) -> dict[str, Any]:
        """expert_weights: the .npz file or its folder (recorded absolute); expert_noise: std scale, 0 = mean action."""
        unknown = sorted(set(options) - {"expert_weights", "expert_noise"})
        if unknown:
            raise StampError(f"unknown adroit env options {unknown}; known: ['expert_noise', 'expert_weights']")
        noise = float(options.get("expert_noise", 0.0))
        if not np.isfinite(noise) or noise < 0:
            raise StampError(f"--expert-noise must be a finite number >= 0 (a scale of the policy's std), got {noise}")
        return {"expert_weights": weights_location(options.get("expert_weights")), "expert_noise": noise}

    @property
    def expert_name(self) -> str:
        return f"hand_dapg DAPG policy ({weights_file(self._weights, self.task).name}, noise {self._noise:g})"

    def expert(self) -> DapgPolicy:
        if self._expert is None:
            obs_dim = int(self._sim.observation_space.shape[0])
            self._expert = DapgPolicy.load(weights_file(self._weights, self.task), self.task, obs_dim, self.action_dim)
        return self._expert

    # ---- episodes -------------------------------------------------------
    def reset(self, episode_seed: int) -> dict[str, np.ndarray]:
        state_obs, _ = self._sim.reset(seed=int(episode_seed))
        self._rng = np.random.default_rng(int(episode_seed))  # the expert's noise, reproducible per episode
        env_state = self._sim.get_env_state()
        self._record = {"episode_seed": int(episode_seed),
                        "variation": {k: np.asarray(env_state[k]).tolist() for k in VARIATION_KEYS[self.task]}}
        return self._observe(state_obs)

    def reset_to(self, record: dict[str, Any], initial_state: np.ndarray) -> dict[str, np.ndarray]:
        obs = self.reset(int(record["episode_seed"]))
        # Every reset starts from the same qpos; a variation lives in the model (body and site positions).
        if self._record["variation"] == record["variation"] and np.array_equal(self.get_sim_state(), initial_state):
            return obs  # the seed alone reproduced the episode, bit for bit
        # Otherwise force the recorded variation, then the stored state (mj_forward perturbs the
        # solver's warm start at the 1e-12 level, so this path replays closely, not bit-exactly).
        self._record = dict(record)
        self._sim.set_env_state({"qpos": self._sim.data.qpos.copy(), "qvel": self._sim.data.qvel.copy(),
                                 **{k: np.asarray(v, dtype=np.float64) for k, v in record["variation"].items()}})
        self.set_sim_state(initial_state)
        return self._observe(self._sim._get_obs())

    def episode_record(self) -> dict[str, Any]:
        return dict(self._record)

    def step(self, action: np.ndarray) -> StepResult:
        state_obs, reward, _terminated, _truncated, info = self._sim.step(np.asarray(action, dtype=np.float64))
        return StepResult(self._observe(state_obs), float(reward), bool(info["success"]), info)

    def expert_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        a = self.expert().action(self._last_state_obs, self._rng, self._noise)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    # ---- observation ----------------------------------------------------
    def _agent_pos(self) -> np.ndarray:
        """The 24 hand joints (wrist and fingers), as DP3's Adroit `agent_pos`; the arm shows in the cloud only."""
        return self._sim.data.qpos[self._hand_qpos].astype(np.float32)

    def env_args(self) -> dict[str, Any]:
        return {
            "env_name": ENV_IDS[self.task],
            "type": "adroit",
            "env_kwargs": {"id": ENV_IDS[self.task], "mujoco_state_spec": "mjSTATE_INTEGRATION"},
        }

    def close(self) -> None:
        self._camera.close()
        self._sim.close()
