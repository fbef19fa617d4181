"""ManiSkill collection end to end: motion-planned demos stored, replayed exactly, resumed after kill -9."""

import json

import h5py
import numpy as np
import pytest

from datagen.collection import CollectConfig, PartsDir
from stamp_ms.data import read_info
from tests.conftest import MANISKILL_ARGS, assert_same_demos, kill_collection, run_cli

pytestmark = pytest.mark.slow  # trains or runs rollouts: `make test-fast` leaves it out


def test_motion_planned_demos_are_stored(maniskill_dataset):
    out, r = maniskill_dataset
    assert "kept 2 / tried" in r.stdout
    info = read_info(out)
    assert (info.suite, info.task, info.num_demos) == ("maniskill", "PickCube-v1", 2)
    cfg = CollectConfig.from_dict(info.config)
    assert cfg.env_options == {"control_mode": "pd_joint_pos", "sim_backend": "physx_cpu", "robot_uids": None}
    assert info.extra["package_versions"]["mani-skill"] == "3.0.1"
    kw = info.env_args["env_kwargs"]
    assert kw["sim_backend"] == "physx_cpu" and kw["robot_uids"] == "panda" and "base_camera" in kw["sensor_configs"]
    with h5py.File(out, "r") as f:
        lengths = []
        for k in ("demo_0", "demo_1"):
            g = f[f"data/{k}"]
            T = int(g.attrs["num_samples"])
            lengths.append(T)
            assert 20 < T <= 150  # the plan's own length, not a fixed one
            assert g["obs/point_cloud"].shape == (T, 1024, 3) and g["obs/agent_pos"].shape == (T, 25)
            assert g["actions"].shape == (T, 8) and g["states"].shape == (T, 70) and g["final_state"].shape == (70,)
            assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0
            assert bool(g.attrs["success"]) and bool(g.attrs["final_success"])
            record = json.loads(g.attrs["episode_record"])
            assert record["episode_seed"] == int(g.attrs["seed"])
            assert "solvePickCube" in g.attrs["expert"]
        assert not np.array_equal(f["data/demo_0/states"][0], f["data/demo_1/states"][0])
    assert not PartsDir(out).exists()


def test_replay_is_exact(maniskill_dataset):
    out, _ = maniskill_dataset
    r = run_cli("inspect_dataset", out, "--replay", "1")
    assert r.returncode == 0, r.stderr
    assert "[OK]" in r.stdout and "max state drift 0," in r.stdout and "max cloud drift 0 m" in r.stdout, r.stdout


def test_killed_run_resumes_and_equals_an_uninterrupted_one(tmp_path, maniskill_dataset):
    ref, _ = maniskill_dataset
    out = tmp_path / "resume.h5"
    assert len(kill_collection(MANISKILL_ARGS, out, parts_done=1, timeout=240)) >= 1 and not out.exists()
    parts = PartsDir(out)
    r = run_cli("collect", *MANISKILL_ARGS, "--out", out)
    assert r.returncode == 0, r.stderr
    assert_same_demos(out, ref, ("demo_0", "demo_1"), ("obs/point_cloud", "actions", "states"))
    assert not parts.exists()


def test_bad_maniskill_arguments_fail_clearly(tmp_path):
    out = tmp_path / "x.h5"
    r = run_cli("collect", "--suite", "maniskill", "--task", "PushT-v1", "--episodes", "1", "--out", out)
    assert r.returncode == 2 and "no expert" in r.stderr and "PickCube-v1" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("collect", "--suite", "maniskill", "--task", "NoSuchTask-v9", "--episodes", "1", "--out", out)
    assert r.returncode == 2 and "Valid tasks" in r.stderr
    r = run_cli("collect", "--suite", "metaworld", "--task", "reach", "--control-mode", "pd_joint_pos", "--episodes", "1", "--out", out)
    assert r.returncode == 2 and "takes no environment options" in r.stderr
    assert not out.exists()


def test_list_tasks_puts_experts_first():
    r = run_cli("collect", "--suite", "maniskill", "--list-tasks")
    lines = r.stdout.splitlines()
    assert r.returncode == 0 and lines[0].endswith("(expert)")
    n = sum(line.endswith("(expert)") for line in lines)
    assert n == 10 and all(line.endswith("(expert)") for line in lines[:n]) and len(lines) > n
