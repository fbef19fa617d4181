"""ManiSkill3 tasks with point-cloud observations and motion-planning experts.

The environment is ManiSkill's own `gym.make(task, obs_mode="pointcloud", num_envs=1, ...)`: its
cloud has one world-frame point per camera pixel (`xyzw`, `rgb`, `segmentation`). ManiSkill does no
filtering or sampling, so this adapter does: invalid points (w = 0) out, the table and the ground
out by segmentation id (a height threshold where the scene has neither), the task's crop box,
optionally Open3D's statistical outlier removal, then farthest-point sampling to N.

The experts are ManiSkill's motion-planning solutions. They drive a whole episode through
`env.step` and are no per-step policies, so `run_expert` hands them a thin gym wrapper whose
every step goes through this adapter and is recorded; the episode ends where the plan ends.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from importlib import metadata
from typing import TYPE_CHECKING, Any, Sequence

import gymnasium as gym
import mani_skill
import mani_skill.envs  # noqa: F401  (registers the task ids)
import numpy as np
import torch
from mani_skill.utils import sapien_utils
from mani_skill.utils.logging_utils import logger as _maniskill_logger
from mani_skill.utils.registration import REGISTERED_ENVS
from mani_skill.utils.structs import Actor, Link

from envs.base import ExpertFailed, ObsConfig, PointCloudEnv, StepCallback, StepResult
from envs.registry import register_suite
from stamp_ms.errors import StampError
from stamp_ms.pointcloud import CameraPose, CropBox, make_cloud

if TYPE_CHECKING:
    from envs.env_spec import EnvSpec

# Without CUDA ManiSkill warns on every env that it renders on the CPU: that is this suite's normal case.
_maniskill_logger.addFilter(lambda record: "CUDA device was not found" not in record.getMessage())

# ManiSkill 3.0.1's Panda motion-planning solutions (mani_skill.examples.motionplanning.panda.solutions).
# Its DrawTriangle and DrawSVG solutions are left out: their PandaStickMotionPlanningSolver passes one
# argument too many to its base class (TypeError on every episode in 3.0.1).
EXPERT_SOLUTIONS = {
    "PickCube-v1": "solvePickCube",
    "PushCube-v1": "solvePushCube",
    "PullCube-v1": "solvePullCube",
    "StackCube-v1": "solveStackCube",
    "PegInsertionSide-v1": "solvePegInsertionSide",
    "PlugCharger-v1": "solvePlugCharger",
    "LiftPegUpright-v1": "solveLiftPegUpright",
    "PlaceSphere-v1": "solvePlaceSphere",
    "PullCubeTool-v1": "solvePullCubeTool",
    "StackPyramid-v1": "solveStackPyramid",
}
PLANNING_CONTROL_MODE = "pd_joint_pos"  # what the planners output; other modes are converted by ManiSkill's tool

# Scene actors that are background, by name (ManiSkill's TableSceneBuilder builds these two).
BACKGROUND_ACTORS = ("table-workspace", "ground")
TABLE_TOP_Z = 0.0  # TableSceneBuilder's table surface; the height fallback drops points at or below it (+1 mm)


@dataclass(frozen=True)
class WorkspaceView:
    """Where the `workspace` camera looks from: it replaces the pose and field of view of ManiSkill's `base_camera`."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float  # vertical, radians

    def sensor_config(self, width: int, height: int) -> dict[str, Any]:
        pose = sapien_utils.look_at(list(self.eye), list(self.target))
        return {"pose": [float(v) for v in pose.raw_pose[0].tolist()], "fov": self.fov, "width": width, "height": height}


# ManiSkill's default base_camera (90 degrees from (0.3, 0, 0.6)) puts ~26 of PickCube's 16,384
# points on the cube. A nearer view with a narrower field covers the objects 4-8x more densely
# (measured per task in docs/maniskill.md); tasks with a wider workspace get a wider view.
_NEAR = WorkspaceView(eye=(0.35, 0.25, 0.35), target=(-0.05, 0.0, 0.05), fov=0.8)
_WIDE = WorkspaceView(eye=(0.45, 0.35, 0.45), target=(-0.05, 0.0, 0.05), fov=1.0)
WORKSPACE_VIEWS: dict[str, WorkspaceView] = {
    "PegInsertionSide-v1": _WIDE,
    "PlugCharger-v1": _WIDE,
    "PullCubeTool-v1": _WIDE,
    "StackPyramid-v1": _WIDE,
}
RENDER_CAMERA = "render_camera"  # ManiSkill's human render camera (render_mode "rgb_array"): images, not clouds
CAMERAS = ("workspace", "base_camera")  # ours, or ManiSkill's own pose and field of view (at our resolution)

# The crop keeps the space above the table in front of the robot. The robot stands at x = -0.615: its
# base and shoulder (x < -0.45) never move and held about half of the robot's sampled points, so they are cut.
MANISKILL_CROP_LOW = (-0.45, -0.7, -0.02)
MANISKILL_CROP_HIGH = (0.7, 0.7, 1.0)

_DEFAULT_OPTIONS = {"control_mode": PLANNING_CONTROL_MODE, "sim_backend": "physx_cpu", "robot_uids": None}
# panda_wristcam's hand camera quadruples the CPU render time per step (50 -> 200 ms, measured);
# the plain Panda has the same arm, so the planners work unchanged. --robot-uids panda_wristcam brings it back.
_ROBOT_SUBSTITUTES = {"panda_wristcam": "panda"}


def env_kwargs(task: str, obs: ObsConfig, control_mode: str, sim_backend: str, robot_uids: str, num_envs: int = 1) -> dict[str, Any]:
    """`gym.make` arguments of a ManiSkill env observed as `obs` says (the `workspace` camera replaces `base_camera`'s pose).
    Refuses a camera or image name this suite does not have."""
    if obs.camera not in CAMERAS:
        raise StampError(f"maniskill camera {obs.camera!r} is unknown; cameras: {', '.join(CAMERAS)} "
                         "(workspace: our per-task pose; base_camera: ManiSkill's own)")
    unknown = [c for c in obs.images if c not in (obs.camera, RENDER_CAMERA)]
    if unknown:
        raise StampError(f"maniskill images {unknown} are not cameras of this env; its cameras are the cloud's "
                         f"({obs.camera}, at {obs.width} x {obs.height}) and {RENDER_CAMERA} "
                         "(ManiSkill's human render camera, the videos' view)")
    view = WORKSPACE_VIEWS.get(task, _NEAR)
    camera = view.sensor_config(obs.width, obs.height) if obs.camera == "workspace" else {"width": obs.width, "height": obs.height}
    return {"obs_mode": "pointcloud", "num_envs": num_envs, "sim_backend": sim_backend, "control_mode": control_mode,
            "robot_uids": robot_uids, "render_mode": "rgb_array", "sensor_configs": {"base_camera": camera}}


def make_observed_env(task: str, kwargs: dict[str, Any]) -> gym.Env:
    """`gym.make(task, **kwargs)`, its failures as a StampError that names them."""
    try:
        return gym.make(task, **kwargs)
    except Exception as e:  # ManiSkill raises assorted types for a bad control mode, robot or a missing GPU library
        raise StampError(f"ManiSkill could not make {task} with {kwargs}: {type(e).__name__}: {e}") from e


def render_camera_rgb(sim: Any, env_ids: Sequence[int] | None = None) -> np.ndarray:
    """(len(env_ids), H, W, 3) uint8 (every scene without `env_ids`): ManiSkill's human render camera (render_mode
    "rgb_array"). Every scene renders; only the asked rows leave the device."""
    rgb = torch.as_tensor(sim.render())
    rgb = rgb.reshape(-1, *rgb.shape[-3:])
    if env_ids is not None:
        rgb = rgb[torch.as_tensor(list(env_ids), device=rgb.device)]
    return rgb.cpu().numpy().astype(np.uint8)


def camera_images(sim: Any, camera: str, pointcloud: dict[str, torch.Tensor], obs: ObsConfig) -> np.ndarray:
    """(E, H, W, 3) uint8 of `camera` in every scene: the render camera, or the cloud's camera. With it the only camera,
    the cloud's colours are its image row by row (no extra render); a robot with cameras of its own (panda_wristcam)
    adds theirs to the cloud, so then the sensor is read by name."""
    if camera == RENDER_CAMERA:
        return render_camera_rgb(sim)
    rgb = pointcloud["rgb"]
    if rgb.shape[1] == obs.height * obs.width:
        return rgb.reshape(-1, obs.height, obs.width, 3).cpu().numpy()
    return sim.get_sensor_images()["base_camera"]["rgb"].cpu().numpy()


def sensor_camera_pose(sim: Any, obs: ObsConfig) -> CameraPose:
    """Where the cloud's camera (ManiSkill's `base_camera` sensor, posed as `obs.camera` says) looks from."""
    cam = sim._sensors["base_camera"]
    m = cam.camera.get_model_matrix()[0].cpu().numpy()  # cam2world, OpenGL axes (looks along -z, +y up) as MuJoCo's
    return CameraPose(name=obs.camera, width=obs.width, height=obs.height, fovy_deg=float(np.degrees(cam.config.fov)),
                      position=tuple(float(v) for v in m[:3, 3]), rotation=tuple(tuple(float(v) for v in row) for row in m[:3, :3]))


def dataset_env_args(task: str, kwargs: dict[str, Any], state_layout: list[tuple[str, int]]) -> dict[str, Any]:
    """A dataset's robomimic-style `env_args`: how to rebuild its env (`gym.make(task, **kwargs)`) and read its states."""
    return {
        "env_name": task,
        "type": "maniskill",
        "env_kwargs": kwargs,
        "max_episode_steps": registered_max_steps(task),
        "state_layout": state_layout,
        "versions": {"mani-skill": mani_skill.__version__, "sapien": metadata.version("sapien")},
    }


def state_layout(sim: Any) -> list[tuple[str, int]]:
    """(name, width) of each block of ManiSkill's flat `get_state()` of one scene, in order."""
    return _flat_layout(sim.get_state_dict())


def registered_max_steps(task: str) -> int | None:
    """The episode limit ManiSkill registers for `task` (the made env's own spec does not carry it)."""
    spec = REGISTERED_ENVS.get(task)
    return int(spec.max_episode_steps) if spec is not None and spec.max_episode_steps else None


def segment_groups(sim: Any) -> tuple[dict[str, np.ndarray], dict[int, str]]:
    """Segmentation ids of the background, the robot and the task's objects in a ManiSkill scene, and each id's name."""
    robot, background, objects = [], [], []
    hidden = {id(o) for o in getattr(sim, "_hidden_objects", [])}
    for sid, obj in sim.segmentation_id_map.items():
        if isinstance(obj, Link):
            robot.append(sid)
        elif isinstance(obj, Actor) and obj.name in BACKGROUND_ACTORS:
            background.append(sid)
        elif isinstance(obj, Actor) and id(obj) not in hidden:
            objects.append(sid)
    groups = {"robot": np.array(robot, dtype=np.int64), "background": np.array(background, dtype=np.int64),
              "objects": np.array(objects, dtype=np.int64)}
    return groups, {sid: obj.name for sid, obj in sim.segmentation_id_map.items()}


def foreground(pointcloud: dict[str, torch.Tensor], background: np.ndarray) -> torch.Tensor:
    """(E, P) bool: valid pixels (w > 0) not on the table or ground (by segmentation id; a height cut where the
    scene has neither). The crop box and the sampling come after."""
    xyzw = pointcloud["xyzw"]
    keep = xyzw[..., 3] > 0
    if len(background):
        seg = pointcloud["segmentation"][..., 0]
        return keep & ~torch.isin(seg, torch.as_tensor(background, dtype=seg.dtype, device=seg.device))
    return keep & (xyzw[..., 2] > TABLE_TOP_Z + 1e-3)


def agent_state(raw: dict[str, Any], sim: Any) -> torch.Tensor:
    """Proprioception (E, D_s): joint positions and velocities, and the TCP pose (forward kinematics of the joints)."""
    parts = [raw["agent"]["qpos"], raw["agent"]["qvel"]]
    if hasattr(sim.agent, "tcp"):
        parts.append(sim.agent.tcp.pose.raw_pose)
    return torch.cat([p.float() for p in parts], dim=-1)


def _solution(task: str):
    from mani_skill.examples.motionplanning.panda import solutions  # imports mplib: only for collection

    return getattr(solutions, EXPERT_SOLUTIONS[task])


def _flat_layout(state: dict[str, Any], prefix: str = "") -> list[tuple[str, int]]:
    """(name, width) of each block of ManiSkill's flattened state vector, in `get_state()` order."""
    out: list[tuple[str, int]] = []
    for k, v in state.items():
        if isinstance(v, dict):
            out += _flat_layout(v, f"{prefix}{k}/")
        else:
            out.append((f"{prefix}{k}", int(v.shape[-1])))
    return out


def _within_budget(steps: int, max_steps: int) -> None:
    """A plan may take at most `max_steps` steps: one more fails the attempt."""
    if steps >= max_steps:
        raise ExpertFailed(f"the plan is longer than --max-steps {max_steps}")


class _ExpertDrive(gym.Wrapper):
    """What a motion planner steps: each reset and step goes through the adapter and is reported."""

    def __init__(self, adapter: "ManiSkillEnv", on_step: StepCallback, max_steps: int) -> None:
        super().__init__(adapter._env)
        self.adapter, self.on_step, self.max_steps = adapter, on_step, max_steps
        self.steps = 0
        self._obs: dict[str, np.ndarray] | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._obs = self.adapter.reset(int(seed))
        self.steps = 0
        return self.adapter.last_raw_obs, {}

    def step(self, action):
        _within_budget(self.steps, self.max_steps)
        action = np.asarray(action.cpu() if torch.is_tensor(action) else action, dtype=np.float32).reshape(-1)
        state = self.adapter.get_sim_state()
        result = self.adapter.step(action)
        self.on_step(self._obs, state, action, result)
        self._obs = result.obs
        self.steps += 1
        return self.adapter.last_raw_obs, result.reward, False, False, result.info


class _ActionLog(gym.Wrapper):
    """Records what a planner commands in a state-only planning env (for a control-mode conversion)."""

    def __init__(self, env: gym.Env, max_steps: int) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []
        self.max_steps = max_steps

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.actions = []
        return self.env.reset(seed=seed, options={"reconfigure": True})  # a fresh scene, as ManiSkillEnv._reset

    def step(self, action):
        _within_budget(len(self.actions), self.max_steps)
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        return self.env.step(action)


@register_suite("maniskill")
class ManiSkillEnv(PointCloudEnv):
    # As ManiSkill's baselines evaluate, so that both success_once and success_at_end mean something
    runs_to_limit = True
    # A restored state places the robot's links by kinematics, not as the step left them: on a motion-planned PickCube
    # demo agent_pos came back within 1.2e-7, full_state within 1.5e-8, and 74 of 75 clouds bit for bit (the other
    # differs in 1 edge point of 1024). A file imported from a trajectory (convert.py) was observed this way already.
    reobserve_atol = 1e-5

    def __init__(self, task: str, obs_config: ObsConfig, control_mode: str, sim_backend: str, robot_uids: str | None) -> None:
        super().__init__(task, obs_config)
        self.control_mode, self.sim_backend = control_mode, sim_backend
        self.robot_uids = robot_uids or self.default_robot(task)
        self.env_kwargs = env_kwargs(task, obs_config, control_mode, sim_backend, self.robot_uids)
        self._env = make_observed_env(task, self.env_kwargs)
        self._sim = self._env.unwrapped
        self.action_dim = int(self._env.action_space.shape[-1])
        self._low = self._env.action_space.low.astype(np.float32).reshape(-1)
        self._high = self._env.action_space.high.astype(np.float32).reshape(-1)
        self.box = CropBox(obs_config.crop_low, obs_config.crop_high)
        self._sort_segments()
        self.state_layout = state_layout(self._sim)
        self._planning_env: gym.Env | None = None
        self._stepped = False
        self._record: dict[str, Any] = {}
        self.last_raw_obs: dict[str, Any] = {}
        self.last_point_segments = np.zeros(0, dtype=np.int16)

    # ---- catalogue ------------------------------------------------------
    @classmethod
    def task_names(cls) -> list[str]:
        """Tasks with an expert first, then every other registered ManiSkill task."""
        experts = cls.expert_tasks()
        return experts + sorted(t for t in REGISTERED_ENVS if t not in experts)

    @classmethod
    def expert_tasks(cls) -> list[str]:
        return [t for t in EXPERT_SOLUTIONS if t in REGISTERED_ENVS]

    @classmethod
    def default_obs_config(cls, task: str | None = None) -> ObsConfig:
        return ObsConfig(camera="workspace", crop_low=MANISKILL_CROP_LOW, crop_high=MANISKILL_CROP_HIGH)

    @classmethod
    def default_max_steps(cls, task: str) -> int:
        return 400  # a budget: planned episodes end with their plan (PickCube ~100 steps)

    @classmethod
    def evaluation_max_steps(cls, task: str, dataset: dict[str, Any], collect_max_steps: int) -> int:
        """The task's registered `max_episode_steps` raised to 1.5 x the demos' mean length, rounded up to 10:
        motion-planned PickCube demos run 50-86 steps against a registered 50, and ManiSkill's own diffusion-policy
        baseline evaluates them with 100. A file that does not store the registered limit (written before it did)
        gets it from ManiSkill's registry."""
        registered = (dataset.get("env_args") or {}).get("max_episode_steps") or registered_max_steps(task)
        demos, steps = int(dataset.get("num_demos") or 0), int(dataset.get("total_steps") or 0)
        if not registered:  # a task registered without a limit: the collection's budget
            registered = collect_max_steps
        if not demos or not steps:
            return int(registered)
        return max(int(registered), int(math.ceil(1.5 * steps / demos / 10) * 10))

    @classmethod
    def check_env_options(cls, options: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(options) - set(_DEFAULT_OPTIONS))
        if unknown:
            raise StampError(f"unknown maniskill env options {unknown}; known: {sorted(_DEFAULT_OPTIONS)}")
        return {**_DEFAULT_OPTIONS, **options}

    @property
    def expert_name(self) -> str:
        return f"mani_skill.examples.motionplanning.panda.solutions.{EXPERT_SOLUTIONS.get(self.task, '(none)')}"

    @staticmethod
    def task_robot(task: str) -> str:
        """The robot ManiSkill builds `task` with when none is asked for (what its own recordings hold)."""
        default = inspect.signature(REGISTERED_ENVS[task].cls.__init__).parameters.get("robot_uids")
        return default.default if default is not None and isinstance(default.default, str) else "panda"

    @classmethod
    def default_robot(cls, task: str) -> str:
        uid = cls.task_robot(task)
        return _ROBOT_SUBSTITUTES.get(uid, uid)

    def _sort_segments(self) -> None:
        self.segments, self.segment_names = segment_groups(self._sim)

    # ---- episodes -------------------------------------------------------
    def _reset(self, seed: int) -> dict[str, Any]:
        """A seeded reset in a fresh physics scene. PhysX CPU keeps contact state across plain resets (an
        episode replayed in a new process diverged at its first grasp, measured), so after any step the
        scene is rebuilt (ManiSkill's `reconfigure`, ~0.4 s): an episode depends on its seed alone."""
        options = {"reconfigure": True} if self._stepped else None
        raw, _ = self._env.reset(seed=seed, options=options)
        if self._stepped:
            self._sort_segments()
        self._stepped = False
        return raw

    def reset(self, episode_seed: int) -> dict[str, np.ndarray]:
        raw = self._reset(int(episode_seed))
        self._record = {"episode_seed": int(episode_seed), "reset_kwargs": {"seed": int(episode_seed)}}
        return self._observe(raw)

    def reset_to(self, record: dict[str, Any], initial_state: np.ndarray) -> dict[str, np.ndarray]:
        self._record = dict(record)
        raw = self._reset(int(record["episode_seed"]))
        if not np.array_equal(self.get_sim_state(), initial_state):
            self.set_sim_state(initial_state)
            return self.observe_current()
        return self._observe(raw)

    def episode_record(self) -> dict[str, Any]:
        return dict(self._record)

    def step(self, action: np.ndarray) -> StepResult:
        self._stepped = True
        raw, reward, _terminated, _truncated, info = self._env.step(np.asarray(action, dtype=np.float32))
        info = {k: (v.item() if torch.is_tensor(v) and v.numel() == 1 else v) for k, v in info.items()}
        return StepResult(self._observe(raw), float(reward), bool(info.get("success", False)), info)

    @property
    def action_low(self) -> np.ndarray:
        return self._low

    @property
    def action_high(self) -> np.ndarray:
        return self._high

    def run_expert(self, episode_seed: int, max_steps: int, on_step: StepCallback) -> None:
        """Run the task's motion-planning solution; convert its joint targets when another control mode is asked for."""
        self.check_expert(self.task)
        solve = _solution(self.task)
        try:
            if self.control_mode == PLANNING_CONTROL_MODE:
                result = solve(_ExpertDrive(self, on_step, max_steps), seed=int(episode_seed))
            else:
                result = self._converted_episode(solve, episode_seed, max_steps, on_step)
        except StampError:  # ours (an expert failure, an empty crop): already says what happened
            raise
        except Exception as e:  # the planners raise assorted errors when no plan exists (ManiSkill's run.py counts them as failures)
            raise ExpertFailed(f"motion planning failed: {type(e).__name__}: {e}") from e
        if isinstance(result, int) and result == -1:
            raise ExpertFailed("the motion planner found no path")

    def _converted_episode(self, solve, episode_seed: int, max_steps: int, on_step: StepCallback):
        """Plan in pd_joint_pos in a state-only env, then let ManiSkill's converter drive this env in our mode."""
        from mani_skill.trajectory.utils.actions import conversion

        if self._planning_env is None:
            self._planning_env = gym.make(self.task, obs_mode="none", num_envs=1, sim_backend=self.sim_backend,
                                          control_mode=PLANNING_CONTROL_MODE, robot_uids=self.robot_uids)
        log = _ActionLog(self._planning_env, max_steps)
        if isinstance(solve(log, seed=int(episode_seed)), int):
            raise ExpertFailed("the motion planner found no path")
        self._planning_env.reset(seed=int(episode_seed), options={"reconfigure": True})
        drive = _ExpertDrive(self, on_step, max_steps)
        drive.reset(seed=int(episode_seed))
        return conversion.from_pd_joint_pos(self.control_mode, log.actions, self._planning_env, drive)

    # ---- observation ----------------------------------------------------
    def observe_current(self) -> dict[str, np.ndarray]:
        """The observation of the simulator's current state (after `set_sim_state`), without stepping."""
        return self._observe(self._sim.get_obs())

    def observe_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Restore `state` and observe it (what the trajectory import stores for every state)."""
        self.set_sim_state(state)
        return self.observe_current()

    def _observe(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
        self.last_raw_obs = raw
        pc = raw["pointcloud"]
        xyzw = pc["xyzw"][0].cpu().numpy()
        seg = pc["segmentation"][0, :, 0].cpu().numpy()
        kept = np.flatnonzero(foreground(pc, self.segments["background"])[0].cpu().numpy())
        rgb = pc["rgb"][0].cpu().numpy()[kept] if self.obs_config.rgb else None
        cloud = make_cloud(xyzw[kept, :3], self.box, self.obs_config.num_points, rgb, outliers=self.obs_config.remove_outliers)
        self.last_point_segments = seg[kept[cloud.indices]]
        obs = {
            "point_cloud": cloud.points,
            "agent_pos": agent_state(raw, self._sim)[0].cpu().numpy(),
            "full_state": self._sim.get_state()[0].cpu().numpy().astype(np.float32),
            "num_padded": np.int32(cloud.num_padded),
        }
        if cloud.rgb is not None:
            obs["point_rgb"] = cloud.rgb
        for name in self.obs_config.images:
            obs[f"images/{name}"] = camera_images(self._sim, name, pc, self.obs_config)[0]
        return obs

    def point_groups(self) -> dict[str, int]:
        """Points of the last cloud on the robot, on the task's objects, and elsewhere (by segmentation)."""
        s = self.last_point_segments
        robot, objects = np.isin(s, self.segments["robot"]), np.isin(s, self.segments["objects"])
        return {"robot": int(robot.sum()), "objects": int(objects.sum()), "other": int((~robot & ~objects).sum())}

    # ---- simulator state ------------------------------------------------
    def get_sim_state(self) -> np.ndarray:
        """ManiSkill's `get_state()`: the flattened `get_state_dict()` (layout in env_args["state_layout"])."""
        return self._sim.get_state()[0].cpu().numpy().astype(np.float64)

    def set_sim_state(self, state: np.ndarray) -> None:
        self._sim.set_state(torch.as_tensor(np.asarray(state, dtype=np.float32)[None]))

    def camera_pose(self) -> CameraPose:
        return sensor_camera_pose(self._sim, self.obs_config)

    def render_rgb(self) -> np.ndarray:
        """ManiSkill's render camera (the task's own 512-px view) of the current state, for videos: the cloud's camera
        has 128 px, too few to see the object."""
        return render_camera_rgb(self._sim)[0]

    def env_args(self) -> dict[str, Any]:
        return dataset_env_args(self.task, self.env_kwargs, self.state_layout)

    def close(self) -> None:
        if self._planning_env is not None:
            self._planning_env.close()
        self._env.close()


def spec_env_kwargs(spec: EnvSpec, sim_backend: str | None = None, num_envs: int = 1) -> dict[str, Any]:
    """`env_kwargs` of an env spec: its control mode, its robot (else the task's default), `sim_backend` (else the
    spec's) and `num_envs` scenes."""
    opts = ManiSkillEnv.check_env_options(spec.env_options)
    robot = opts["robot_uids"] or ManiSkillEnv.default_robot(spec.task)
    return env_kwargs(spec.task, spec.obs, opts["control_mode"], sim_backend or opts["sim_backend"], robot, num_envs)
