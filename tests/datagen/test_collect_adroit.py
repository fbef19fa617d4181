"""Adroit collection end to end with the DAPG experts: stored, replayed exactly, resumed after kill -9; bad weights refused."""

import json
import os
import pickle

import h5py
import numpy as np
import pytest

from datagen.collection import CollectConfig, PartsDir
from envs.adroit_expert import DapgPolicy, weights_file, weights_location
from stamp_ms.data import read_info
from stamp_ms.errors import StampError
from tests.conftest import ADROIT_ARGS, adroit_experts_or_skip, assert_same_demos, kill_collection, run_cli

pytestmark = pytest.mark.slow  # trains or runs rollouts: `make test-fast` leaves it out


def test_expert_demos_are_stored(adroit_dataset):
    out, r = adroit_dataset
    assert "kept 2 / tried 2" in r.stdout and "adroit/hammer" in r.stdout
    info = read_info(out)
    assert (info.suite, info.task, info.num_demos) == ("adroit", "hammer", 2)
    cfg = CollectConfig.from_dict(info.config)
    assert cfg.env_options == {"expert_weights": weights_location(), "expert_noise": 0.0}
    assert info.extra["package_versions"]["gymnasium-robotics"] == "1.4.2"
    assert info.env_args["env_kwargs"]["id"] == "AdroitHandHammer-v1"
    with h5py.File(out, "r") as f:
        for k in ("demo_0", "demo_1"):
            g = f[f"data/{k}"]
            assert g["obs/point_cloud"].shape == (60, 1024, 3) and g["obs/agent_pos"].shape == (60, 24)
            assert g["obs/full_state"].shape == (60, 46) and g["actions"].shape == (60, 26)
            assert np.abs(g["actions"][()]).max() <= 1.0
            assert bool(g.attrs["success"]) and 0 <= int(g.attrs["success_step"]) < 60
            record = json.loads(g.attrs["episode_record"])
            assert record["episode_seed"] == int(g.attrs["seed"]) and set(record["variation"]) == {"board_pos"}
            assert "hammer-v0_dapg_policy.npz" in g.attrs["expert"]
        # every reset starts from one qpos; the variation (the nail board's height) is in the model
        boards = [json.loads(f[f"data/{k}"].attrs["episode_record"])["variation"]["board_pos"] for k in ("demo_0", "demo_1")]
        assert boards[0] != boards[1]
        assert not np.array_equal(f["data/demo_0/obs/full_state"][0], f["data/demo_1/obs/full_state"][0])


def test_replay_is_exact_and_render_draws(adroit_dataset, tmp_path):
    out, _ = adroit_dataset
    r = run_cli("inspect_dataset", out, "--replay", "1", "--render", tmp_path / "c.png")
    assert r.returncode == 0, r.stderr
    assert "[OK]" in r.stdout and "max state drift 0," in r.stdout and "max cloud drift 0 m" in r.stdout, r.stdout
    assert (tmp_path / "c.png").stat().st_size > 10_000


def test_other_expert_settings_are_refused(adroit_dataset):
    out, _ = adroit_dataset
    before = out.read_bytes()
    r = run_cli("collect", *ADROIT_ARGS, "--expert-noise", "0.1", "--out", out)
    assert r.returncode != 0 and "other settings" in r.stderr and "expert_noise" in r.stderr, r.stderr
    assert out.read_bytes() == before


def test_killed_run_resumes_and_equals_an_uninterrupted_one(tmp_path, adroit_dataset):
    ref, _ = adroit_dataset
    out = tmp_path / "resume.h5"
    assert len(kill_collection(ADROIT_ARGS, out, parts_done=1, timeout=120, poll=0.05)) >= 1
    parts = PartsDir(out)
    r = run_cli("collect", *ADROIT_ARGS, "--out", out)
    assert r.returncode == 0, r.stderr
    assert_same_demos(out, ref, ("demo_0", "demo_1"), ("obs/point_cloud", "actions", "states"))
    assert not parts.exists()


# ---- bad weights ------------------------------------------------------------


def test_missing_weights_say_where_they_come_from(tmp_path):
    r = run_cli("collect", "--suite", "adroit", "--task", "door", "--episodes", "1", "--max-steps", "5",
                "--expert-weights", tmp_path / "nowhere", "--out", tmp_path / "x.h5")
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    assert "does not exist" in r.stderr and "hand_dapg" in r.stderr and "--expert-weights" in r.stderr
    assert "STAMP_ADROIT_EXPERTS" in r.stderr and not (tmp_path / "x.h5").exists()


def _good_arrays(obs_dim: int = 46, act_dim: int = 26) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"W0": rng.normal(size=(8, obs_dim)), "b0": np.zeros(8), "W1": rng.normal(size=(act_dim, 8)), "b1": np.zeros(act_dim),
            "in_shift": np.zeros(obs_dim), "in_scale": np.ones(obs_dim), "out_shift": np.zeros(act_dim),
            "out_scale": np.ones(act_dim), "log_std": np.zeros(act_dim)}


def test_wrong_shapes_are_refused(tmp_path):
    path = tmp_path / "hammer.npz"
    np.savez(path, **_good_arrays(obs_dim=39))  # the door's observation size
    with pytest.raises(StampError, match=r"does not fit adroit/hammer \(observation 46, action 26\).*W0 \(8, 39\)"):
        DapgPolicy.load(path, "hammer", 46, 26)
    np.savez(path, **_good_arrays(act_dim=28))
    with pytest.raises(StampError, match="the last layer gives 28 actions"):
        DapgPolicy.load(path, "hammer", 46, 26)
    a = _good_arrays()
    del a["log_std"]
    np.savez(path, **a)
    with pytest.raises(StampError, match="log_std"):
        DapgPolicy.load(path, "hammer", 46, 26)


def test_files_that_need_pickle_are_refused(tmp_path):
    obj = tmp_path / "objects.npz"
    np.savez(obj, **_good_arrays(), extra=np.array([{"a": 1}], dtype=object))
    raw = tmp_path / "policy.pickle"
    raw.write_bytes(pickle.dumps({"W0": np.zeros((8, 46))}))  # what hand_dapg ships: a pickled policy object
    for path in (obj, raw):
        with pytest.raises(StampError, match="needs pickle"):
            DapgPolicy.load(path, "hammer", 46, 26)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(StampError, match="not a readable .npz"):
        DapgPolicy.load(junk, "hammer", 46, 26)


def test_a_folder_or_a_file_or_the_environment_variable_point_at_the_weights(tmp_path, monkeypatch):
    assert weights_file(str(tmp_path), "pen") == tmp_path / "pen-v0_dapg_policy.npz"
    assert weights_file(str(tmp_path / "mine.npz"), "pen") == tmp_path / "mine.npz"
    monkeypatch.setenv("STAMP_ADROIT_EXPERTS", str(tmp_path))
    assert weights_location() == str(tmp_path.resolve()) and weights_location("other") == os.path.abspath("other")


def test_images_of_another_camera_are_stored_beside_the_cloud(tmp_path):
    """--images in Adroit: the named camera's RGB frames (here the far "vil_camera"; the cloud stays the "fixed" one's),
    and a camera the model lacks is refused with the ones it has."""
    adroit_experts_or_skip()
    out = tmp_path / "hammer.h5"
    small = ("--width", "64", "--height", "64", "--num-points", "64", "--valid-fraction", "0")
    r = run_cli("collect", *ADROIT_ARGS[:4], "--episodes", "1", *ADROIT_ARGS[6:], *small, "--images", "vil_camera", "--out", out)
    assert r.returncode == 0, r.stderr
    cfg = CollectConfig.from_dict(read_info(out).config)
    assert cfg.obs.images == ("vil_camera",) and cfg.obs.camera == "fixed"
    with h5py.File(out, "r") as f:
        frames, cloud = f["data/demo_0/obs/images/vil_camera"][()], f["data/demo_0/obs/point_cloud"]
        assert frames.shape == (cloud.shape[0], 64, 64, 3) and frames.dtype == np.uint8
        assert frames.std() > 5 and not np.array_equal(frames[0], frames[-1])  # a scene, and the hand moves in it
    r = run_cli("collect", *ADROIT_ARGS[:4], "--episodes", "1", *ADROIT_ARGS[6:], *small, "--images", "top",
                "--out", tmp_path / "bad.h5")
    assert r.returncode == 2 and "camera 'top' is not in this model; cameras:" in r.stderr and "vil_camera" in r.stderr
    assert not (tmp_path / "bad.h5").exists()
