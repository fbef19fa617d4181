"""The ManiSkill adapter against ManiSkill's own segmentation and state: filtering, proprioception, exact states."""

import subprocess
import sys

import numpy as np
import pytest

from envs import make_env, suite_class
from stamp_ms.errors import StampError
from tests.conftest import REPO


@pytest.fixture(scope="module")
def pick_cube():
    env = make_env("maniskill", "PickCube-v1")
    env.reset(7)
    yield env
    env.close()


def test_import_envs_loads_no_simulator():
    code = ("import sys, envs; from envs import suite_class; assert not {'sapien', 'mani_skill', 'mujoco', 'metaworld'} & set(sys.modules); "
            "suite_class('metaworld'); assert 'metaworld' in sys.modules and 'sapien' not in sys.modules, 'metaworld loaded sapien'")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_observation_shapes_and_dtypes(pick_cube):
    obs = pick_cube.reset(7)
    assert obs["point_cloud"].shape == (1024, 3) and obs["point_cloud"].dtype == np.float32
    assert obs["agent_pos"].shape == (25,) and obs["agent_pos"].dtype == np.float32  # qpos 9, qvel 9, tcp pose 7
    assert obs["full_state"].shape == (70,) and np.isfinite(obs["point_cloud"]).all()
    assert pick_cube.action_dim == 8 and pick_cube.action_low.shape == (8,)
    assert (pick_cube.action_low < pick_cube.action_high).all()


@pytest.mark.parametrize("task", ["PickCube-v1", "StackCube-v1"])
def test_no_table_or_floor_points_and_objects_are_seen(task):
    env = make_env("maniskill", task)
    try:
        obs = env.reset(3)
        seg = env.last_point_segments
        names = {env.segment_names[int(s)] for s in np.unique(seg)}
        assert not names & {"table-workspace", "ground"}, names
        groups = env.point_groups()
        assert groups["objects"] > 50 and groups["robot"] > 50 and groups["other"] == 0, groups
        objects = [env.segment_names[int(s)] for s in env.segments["objects"]]
        for name in objects:  # every object of the task is in the cloud (StackCube: both cubes)
            sid = [s for s, n in env.segment_names.items() if n == name][0]
            assert (seg == sid).sum() > 10, (name, (seg == sid).sum())
        lo, hi = np.array(env.obs_config.crop_low), np.array(env.obs_config.crop_high)
        assert ((obs["point_cloud"] >= lo) & (obs["point_cloud"] <= hi)).all()
    finally:
        env.close()


def test_agent_pos_is_proprioception_only(pick_cube):
    env = pick_cube
    obs = env.reset(11)
    state = env.get_sim_state()
    moved = state.copy()
    i = 0
    for name, width in env.state_layout:  # move the cube 5 cm, robot untouched
        if name == "actors/cube":
            moved[i] += 0.05
        i += width
    env.set_sim_state(moved)
    other = env.observe_current()
    env.set_sim_state(state)
    assert np.allclose(other["agent_pos"], obs["agent_pos"], atol=1e-6)  # the robot's own state did not change
    assert np.abs(other["full_state"] - obs["full_state"]).max() > 0.04  # the task's state did
    assert not np.array_equal(other["point_cloud"], obs["point_cloud"])  # and the camera saw it


def test_seeded_reset_and_state_restore_are_exact(pick_cube):
    env = pick_cube
    a = env.reset(5)
    s0 = env.get_sim_state()
    for _ in range(3):
        env.step(np.zeros(8, np.float32))
    b = env.reset_to(env.episode_record(), s0)
    assert np.array_equal(a["point_cloud"], b["point_cloud"]) and np.array_equal(env.get_sim_state(), s0)
    assert env.reset(6)["full_state"].tolist() != a["full_state"].tolist()  # another seed, another variation


def test_camera_metadata_is_complete(pick_cube):
    args = pick_cube.env_args()
    kw = args["env_kwargs"]
    assert kw["sim_backend"] == "physx_cpu" and kw["control_mode"] == "pd_joint_pos" and kw["obs_mode"] == "pointcloud"
    cam = kw["sensor_configs"]["base_camera"]
    assert cam["width"] == 128 and len(cam["pose"]) == 7 and cam["fov"] > 0
    assert args["versions"]["mani-skill"] == "3.0.1" and args["versions"]["sapien"]
    assert sum(w for _, w in args["state_layout"]) == 70
    pose = pick_cube.camera_pose()
    assert np.allclose(pose.position, cam["pose"][:3], atol=1e-6)


def test_bad_task_camera_and_options_fail_clearly():
    cls = suite_class("maniskill")
    with pytest.raises(StampError, match="Valid tasks"):
        cls.canonical_task("PickTheMoon-v1")
    assert cls.task_names()[: len(cls.expert_tasks())] == cls.expert_tasks()
    assert "PickCube-v1" in cls.expert_tasks() and len(cls.expert_tasks()) == 10
    with pytest.raises(StampError, match="no expert.*PickCube-v1"):
        cls.check_expert("PushT-v1")
    with pytest.raises(StampError, match="unknown maniskill env options"):
        cls.check_env_options({"contrl_mode": "pd_joint_pos"})
    with pytest.raises(StampError, match="camera 'hand'"):
        from envs.base import ObsConfig

        make_env("maniskill", "PickCube-v1", ObsConfig(camera="hand"))


def test_images_are_the_cloud_cameras_colours_and_the_render_camera():
    """--images in ManiSkill: the cloud's camera (its colours, row by row: no extra render) and the videos' render
    camera; any other name is refused with the cameras there are."""
    import dataclasses

    obs_cfg = suite_class("maniskill").default_obs_config("PickCube-v1")
    with make_env("maniskill", "PickCube-v1", dataclasses.replace(obs_cfg, images=("workspace", "render_camera"))) as env:
        obs = env.reset(7)
        own, render = obs["images/workspace"], obs["images/render_camera"]
        assert own.shape == (obs_cfg.height, obs_cfg.width, 3) and own.dtype == np.uint8 and own.std() > 10
        assert render.dtype == np.uint8 and render.shape[-1] == 3 and render.shape[0] >= 256
        assert np.array_equal(env.last_raw_obs["pointcloud"]["rgb"][0].cpu().numpy().reshape(own.shape), own)
        stepped = env.step(np.zeros(env.action_dim, np.float32)).obs
        assert set(stepped) >= {"images/workspace", "images/render_camera"}
    with pytest.raises(StampError, match=r"images \['hand'\] are not cameras of this env"):
        make_env("maniskill", "PickCube-v1", dataclasses.replace(obs_cfg, images=("hand",)))
