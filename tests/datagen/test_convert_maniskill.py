"""ManiSkill's trajectory format both ways: a motion-planning recording of ManiSkill's own imported, ours replayed by
ManiSkill and read by its ManiSkillTrajectoryDataset."""

import json
import re
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from stamp_ms.data import read_info
from tests.conftest import REPO, run_cli

pytestmark = pytest.mark.slow


def maniskill(module: str, *args: str) -> subprocess.CompletedProcess:
    """One of ManiSkill's own scripts, as its docs run it."""
    r = subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


@pytest.fixture(scope="module")
def motion_planned(tmp_path_factory):
    """x.h5 + x.json as ManiSkill's motion-planning script records them (one PickCube-v1 episode)."""
    root = tmp_path_factory.mktemp("ms_record")
    maniskill("mani_skill.examples.motionplanning.panda.run", "-e", "PickCube-v1", "-n", "1", "--record-dir", root,
              "--traj-name", "x", "-b", "cpu")
    return root / "PickCube-v1" / "motionplanning" / "x.h5"


def flat_env_states(traj: h5py.Group, layout: list) -> np.ndarray:
    return np.concatenate([traj[f"env_states/{name}"][()] for name, _ in layout], axis=1)


def test_motion_planned_trajectory_imports_and_replays(motion_planned, tmp_path):
    out = tmp_path / "imported.h5"
    r = run_cli("convert", "--from", "maniskill", motion_planned, "--out", out)
    assert r.returncode == 0, r.stderr
    assert "converted 1 episodes" in r.stdout and "holds out none" in r.stderr  # one demo: said, as collect says it
    info = read_info(out)
    assert (info.suite, info.task, info.num_demos) == ("maniskill", "PickCube-v1", 1)
    assert info.config["source"]["format"] == "maniskill" and info.config["env_options"]["control_mode"] == "pd_joint_pos"
    with h5py.File(motion_planned, "r") as src, h5py.File(out, "r") as f:
        traj, demo = src["traj_0"], f["data/demo_0"]
        T = len(traj["actions"])
        states = flat_env_states(traj, info.env_args["state_layout"])
        assert demo["actions"].shape == (T, 8) and demo["states"].shape == (T, 70) and demo["obs/point_cloud"].shape == (T, 1024, 3)
        assert np.array_equal(demo["actions"][()], traj["actions"][()])
        assert np.array_equal(demo["states"][()], states[:-1]) and np.array_equal(demo["final_state"][()], states[-1])
        clouds = demo["obs/point_cloud"][()]
        assert np.isfinite(clouds).all() and (np.ptp(clouds, axis=1).max(axis=-1) > 0.05).all()  # real clouds, not a repeated point
        assert bool(demo.attrs["success"]) and demo.attrs["expert"] == "maniskill-trajectory (motionplanning)"
        assert json.loads(demo.attrs["episode_record"])["episode_seed"] == 0
    r = run_cli("inspect_dataset", out, "--replay", "0")
    assert r.returncode == 0 and "[OK]" in r.stdout, r.stdout + r.stderr
    r = run_cli("inspect_dataset", out, "--replay", "0", "--by-states")  # the import rendered exactly these states
    assert r.returncode == 0 and f"clouds identical in {T}/{T} frames, max cloud drift 0 m" in r.stdout, r.stdout + r.stderr


def test_export_replays_in_maniskill(maniskill_dataset, tmp_path):
    ours, _ = maniskill_dataset
    stem = tmp_path / "exported"
    r = run_cli("convert", "--to", "maniskill", ours, "--out", stem)
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "exported.json").read_text())
    assert meta["env_info"]["env_id"] == "PickCube-v1" and all(ep["success"] for ep in meta["episodes"])
    r = maniskill("mani_skill.trajectory.replay_trajectory", "--traj-path", tmp_path / "exported.h5", "--use-env-states",
                  "-b", "physx_cpu")
    assert re.search(r"Replayed 2 episodes, 2/2=100\.00%", r.stdout), r.stdout
    assert "not replayed successfully" not in r.stdout + r.stderr

    with h5py.File(ours, "r") as a, h5py.File(tmp_path / "exported.h5", "r") as b:
        layout = json.loads(a["data"].attrs["env_args"])["state_layout"]
        for k in (0, 1):
            demo, traj = a[f"data/demo_{k}"], b[f"traj_{k}"]
            assert np.array_equal(traj["actions"][()], demo["actions"][()])
            assert np.array_equal(flat_env_states(traj, layout), np.vstack([demo["states"][()], demo["final_state"][()][None]]))
            assert int(np.argmax(traj["success"][()])) == demo.attrs["success_step"]  # ManiSkill's flags agree with ours
    # ManiSkill's workflow for its learners: replay with observations, then its own dataset class reads the file
    maniskill("mani_skill.trajectory.replay_trajectory", "--traj-path", tmp_path / "exported.h5", "--use-env-states",
              "-b", "physx_cpu", "-o", "state", "--save-traj")
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset

    (replayed,) = tmp_path.glob("exported.state.*.h5")
    ds = ManiSkillTrajectoryDataset(str(replayed))
    with h5py.File(ours, "r") as a:
        per_demo = [a[f"data/demo_{k}/actions"][()] for k in (0, 1)]
    assert len(ds) == sum(map(len, per_demo)) and np.array_equal(np.asarray(ds.actions), np.vstack(per_demo))
    last_steps = np.cumsum([len(x) for x in per_demo]) - 1
    assert np.asarray(ds[0]["obs"]).shape[-1] > 0 and np.asarray(ds.success)[last_steps].all()  # each episode ends a success
    r = run_cli("convert", "--to", "maniskill", ours, "--out", stem)
    assert r.returncode == 2 and "left untouched" in r.stderr


def test_unusable_inputs_are_refused(motion_planned, reach_dataset, tmp_path):
    def convert(src):
        out = tmp_path / "out.h5"
        r = run_cli("convert", "--from", "maniskill", src, "--out", out)
        assert r.returncode == 2 and "Traceback" not in r.stderr and not out.exists(), r.stderr
        return r.stderr

    def copy_pair(name):
        src = tmp_path / f"{name}.h5"
        shutil.copy(motion_planned, src)
        shutil.copy(motion_planned.with_suffix(".json"), src.with_suffix(".json"))
        return src

    stateless = copy_pair("stateless")
    with h5py.File(stateless, "a") as f:
        del f["traj_0/env_states"]
    err = convert(stateless)
    assert "no env_states" in err and "replay_trajectory" in err

    renamed = copy_pair("renamed")
    with h5py.File(renamed, "a") as f:
        f.move("traj_0/env_states/actors/cube", "traj_0/env_states/actors/box")
    assert "'actors/box': 13" in convert(renamed)

    lonely = tmp_path / "lonely.h5"
    shutil.copy(motion_planned, lonely)
    assert "lonely.json is missing" in convert(lonely)

    metaworld, _ = reach_dataset
    r = run_cli("convert", "--to", "maniskill", metaworld, "--out", tmp_path / "mw")
    assert r.returncode == 2 and "is a metaworld dataset" in r.stderr and not (tmp_path / "mw.h5").exists()


@pytest.mark.parametrize("meta,says", [
    ([], "holds an array, not the object ManiSkill writes (env_info, episodes)"),
    ("trajectory", "holds a string, not the object ManiSkill writes"),
    ({"episodes": []}, "lists no episodes"),
    ({"episodes": {"0": {}}}, "episodes is not an array of objects each with a whole-number episode_id"),
    ({"episodes": [{"episode_seed": 0}]}, "episodes is not an array of objects each with a whole-number episode_id"),
    ({"episodes": [{"episode_id": 0}], "env_info": ["PickCube-v1"]}, "env_info is an array, not an object"),
    ({"episodes": [{"episode_id": 0}], "env_info": {"env_id": "PickCube-v1", "env_kwargs": 3}}, "env_info.env_kwargs is a number"),
])
def test_a_trajectory_json_of_the_wrong_shape_is_named(tmp_path, meta, says):
    """traj.json holding [] gave AttributeError: 'list' object has no attribute 'get'. Refused before ManiSkill loads."""
    src = tmp_path / "traj.h5"
    with h5py.File(src, "w") as f:
        f.create_dataset("traj_0/actions", data=np.zeros((3, 8), dtype=np.float32))
    src.with_suffix(".json").write_text(json.dumps(meta))
    out = tmp_path / "out.h5"
    r = run_cli("convert", "--from", "maniskill", src, "--out", out)
    assert r.returncode == 2 and "Traceback" not in r.stderr and not out.exists(), r.stderr
    assert r.stderr.startswith(f"error: {src.with_suffix('.json')}") and says in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
