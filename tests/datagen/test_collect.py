import dataclasses

import h5py
import numpy as np
import pytest

from datagen.collection import CollectConfig, PartsDir
from datagen.recloud import sha256_of as sha
from stamp_ms.data import Episode, read_info
from tests.conftest import kill_collection, run_cli


@pytest.mark.slow
def test_real_collection(reach_dataset):
    out, r = reach_dataset
    assert "kept 2 / tried" in r.stdout
    info = read_info(out)
    assert (info.suite, info.task, info.num_demos, info.total) == ("metaworld", "reach-v3", 2, 200)
    cfg = CollectConfig.from_dict(info.config)
    assert cfg.obs.camera == "corner2" and cfg.obs.num_points == 1024 and cfg.max_steps == 100
    assert info.extra["package_versions"]["mujoco"] == "3.3.0"
    assert "datagen/collect.py" in info.extra["command"]
    with h5py.File(out, "r") as f:
        g = f["data/demo_0"]
        assert g["obs/point_cloud"].shape == (100, 1024, 3)
        assert g["obs/agent_pos"].shape == (100, 9) and g["obs/full_state"].shape == (100, 39)
        assert g["actions"].shape == (100, 4) and np.abs(g["actions"][()]).max() <= 1.0
        assert bool(g.attrs["success"]) and 0 <= g.attrs["success_step"] < 100
        assert g["states"].shape[0] == 100
        assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0
        # the two demos are different variations
        assert not np.array_equal(f["data/demo_0/obs/full_state"][0], f["data/demo_1/obs/full_state"][0])
    assert not PartsDir(out).exists()
    # 2 demos at the default --valid-fraction 0.1 hold none out: said, with how many episodes would (issue #26)
    assert "--valid-fraction 0.1 of 2 demo(s) holds out none" in r.stderr and "at least 6 at this fraction" in r.stderr


def test_second_run_does_nothing_and_changes_nothing(reach_dataset):
    out, _ = reach_dataset
    before = sha(out)
    r = run_cli("collect", "--task", "reach", "--episodes", "2", "--max-steps", "100", "--out", out)
    assert r.returncode == 0 and "nothing to do" in r.stdout
    assert sha(out) == before


def test_another_split_of_a_complete_file_is_refused_not_ignored(reach_dataset):
    out, _ = reach_dataset
    before = sha(out)
    r = run_cli("collect", "--task", "reach", "--episodes", "2", "--max-steps", "100", "--valid-fraction", "0.5", "--out", out)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "0 of 2 demos in mask/valid" in r.stderr and "would list 1" in r.stderr and "Nothing was changed" in r.stderr
    assert sha(out) == before


def test_mismatched_settings_are_refused(reach_dataset):
    out, _ = reach_dataset
    before = sha(out)
    r = run_cli("collect", "--task", "reach", "--episodes", "3", "--max-steps", "100", "--num-points", "512", "--out", out)
    assert r.returncode != 0
    assert "other settings" in r.stderr and "num_points" in r.stderr and "Traceback" not in r.stderr
    assert sha(out) == before


@pytest.mark.slow
def test_extending_keeps_existing_demos(tmp_path, reach_dataset):
    src, _ = reach_dataset
    out = tmp_path / "more.h5"
    out.write_bytes(src.read_bytes())
    r = run_cli("collect", "--task", "reach", "--episodes", "3", "--max-steps", "100", "--out", out)
    assert r.returncode == 0, r.stderr
    assert "1 new attempts" in r.stdout
    with h5py.File(src, "r") as a, h5py.File(out, "r") as b:
        assert len(b["data"].keys()) == 3
        for k in ("demo_0", "demo_1"):
            assert np.array_equal(a[f"data/{k}/obs/point_cloud"][()], b[f"data/{k}/obs/point_cloud"][()])


@pytest.mark.slow
def test_killed_run_resumes_with_only_missing_episodes(tmp_path):
    out = tmp_path / "resume.h5"
    done_before = kill_collection(["--task", "reach", "--episodes", "4", "--max-steps", "80"], out, parts_done=2, timeout=240)
    parts = PartsDir(out)
    assert len(done_before) >= 2
    assert not out.exists()  # no half-written output
    r = run_cli("collect", "--task", "reach", "--episodes", "4", "--max-steps", "80", "--out", out)
    assert r.returncode == 0, r.stderr
    new = int(r.stdout.split(" new attempts")[0].rsplit(";", 1)[1])
    tried = int(r.stdout.split("/ tried ")[1].split()[0])
    assert new == tried - len(done_before)  # only the missing attempts ran
    info = read_info(out)
    assert info.num_demos == 4
    # the resumed file equals an uninterrupted collection of the same settings
    ref = tmp_path / "ref.h5"
    assert run_cli("collect", "--task", "reach", "--episodes", "4", "--max-steps", "80", "--workers", "2", "--out", ref).returncode == 0
    with h5py.File(out, "r") as a, h5py.File(ref, "r") as b:
        for k in a["data"].keys():
            assert np.array_equal(a[f"data/{k}/obs/point_cloud"][()], b[f"data/{k}/obs/point_cloud"][()]), k
            assert a[f"data/{k}"].attrs["seed"] == b[f"data/{k}"].attrs["seed"]
    assert not parts.exists()


@pytest.mark.slow
def test_bad_arguments_fail_clearly(tmp_path):
    r = run_cli("collect", "--task", "reach", "--episodes", "0", "--out", tmp_path / "x.h5")
    assert r.returncode != 0 and "must be at least 1" in r.stderr
    r = run_cli("collect", "--task", "reach-the-moon", "--episodes", "1", "--out", tmp_path / "x.h5")
    assert r.returncode == 2 and "Valid tasks (50)" in r.stderr and "assembly-v3" in r.stderr
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    r = run_cli("collect", "--task", "reach", "--episodes", "1", "--out", blocker / "x.h5")
    assert r.returncode == 2 and f"argument --out: {blocker} is a file, so {blocker / 'x.h5'} cannot be created under it" in r.stderr
    r = run_cli("collect", "--task", "reach", "--episodes", "1", "--out", tmp_path / "x.txt")
    assert r.returncode == 2 and ".h5" in r.stderr
    r = run_cli("collect", "--task", "reach", "--episodes", "1", "--crop-low", "0", "0", "5", "--crop-high", "1", "1", "1", "--out", tmp_path / "x.h5")
    assert r.returncode == 2 and "crop box" in r.stderr
    r = run_cli("collect", "--task", "reach", "--episodes", "1", "--obs-preset", "tabletop", "--out", tmp_path / "x.h5")
    assert r.returncode == 2 and "'tabletop' is not one of metaworld's: default, with-table" in r.stderr
    assert not any(p.suffix == ".h5" for p in tmp_path.iterdir())


def test_empty_crop_is_an_error_and_writes_no_output(tmp_path):
    out = tmp_path / "empty.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "1", "--max-steps", "5",
                "--crop-low", "5", "5", "5", "--crop-high", "6", "6", "6", "--out", out)
    assert r.returncode == 2 and "empty after cropping" in r.stderr and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []  # the output, its parts folder (made before the first cloud) and its lock


def test_a_camera_the_model_lacks_leaves_no_parts_folder_and_keeps_finished_attempts(tmp_path):
    """--camera is checked only when the first environment is built, after OUT.parts/ was made: a refusal then removes
    a parts folder that holds nothing but its settings, and keeps one that holds a finished attempt (the resume)."""
    bad = ("--task", "reach", "--episodes", "1", "--max-steps", "100", "--camera", "nosuchcam")
    says = "error: camera 'nosuchcam' is not in this model; cameras: "
    for workers in ("1", "2"):  # in worker processes too: an initializer's error gave BrokenProcessPool's traceback
        fresh = tmp_path / f"fresh-{workers}"
        r = run_cli("collect", *bad, "--workers", workers, "--out", fresh / "x.h5")
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert list(fresh.iterdir()) == []
    out = tmp_path / "resumed" / "x.h5"
    cfg = CollectConfig.suite_default("metaworld", "reach", max_steps=100)
    parts = PartsDir(out)
    parts.open(dataclasses.replace(cfg, obs=dataclasses.replace(cfg.obs, camera="nosuchcam")).to_dict())  # this command's
    parts.save(Episode(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.uint8), {},
                       attrs={"attempt": 0, "seed": 0, "success": False}))  # a finished (failed) attempt 0
    settings = (parts.root / "settings.json").read_bytes()
    r = run_cli("collect", *bad, "--out", out)
    assert r.returncode == 2 and says in r.stderr, r.stderr  # same settings: it resumed, and built an environment
    assert parts.done() == {0: False} and (parts.root / "settings.json").read_bytes() == settings and not out.exists()


def test_list_tasks():
    r = run_cli("collect", "--list-tasks")
    assert r.returncode == 0 and len(r.stdout.split()) == 50


@pytest.mark.slow
def test_images_beside_the_clouds_are_stored_inspected_and_exported(tmp_path):
    """--images: each camera's uint8 RGB frames under obs/images/<camera>, upright, beside an unchanged cloud; the
    summary lists them and the LeRobot export carries them as image features (one PNG per frame)."""
    import io
    import json

    import pyarrow.parquet as pq
    from PIL import Image

    out = tmp_path / "reach.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "1", "--max-steps", "50", "--width", "64", "--height", "64",
                "--num-points", "64", "--images", "corner,topview", "--valid-fraction", "0", "--out", out)
    assert r.returncode == 0, r.stderr
    assert CollectConfig.from_dict(read_info(out).config).obs.images == ("corner", "topview")
    with h5py.File(out, "r") as f:
        corner, top = f["data/demo_0/obs/images/corner"][()], f["data/demo_0/obs/images/topview"][()]
        cloud = f["data/demo_0/obs/point_cloud"]
        assert corner.shape == top.shape == (cloud.shape[0], 64, 64, 3) and corner.dtype == np.uint8
        assert not np.array_equal(corner, top) and not np.array_equal(corner[0], corner[-1])  # two views; the arm moves
    s = run_cli("inspect_dataset", out, "--json")
    assert s.returncode == 0, s.stderr
    assert json.loads(s.stdout)["arrays"]["obs/images/corner"]["shape"] == [cloud.shape[0], 64, 64, 3]
    lerobot = tmp_path / "lerobot"
    r = run_cli("convert", "--to", "lerobot", out, "--out", lerobot)
    assert r.returncode == 0, r.stderr
    info = json.loads((lerobot / "meta/info.json").read_text())
    assert info["features"]["observation.images.topview"] == {"dtype": "image", "shape": [64, 64, 3],
                                                              "names": ["height", "width", "channels"]}
    column = pq.read_table(next((lerobot / "data").rglob("*.parquet"))).column("observation.images.topview")
    back = np.stack([np.asarray(Image.open(io.BytesIO(cell["bytes"]))) for cell in column.to_pylist()])
    assert np.array_equal(back, top)
    stats = json.loads((lerobot / "meta/stats.json").read_text())["observation.images.topview"]
    assert np.allclose(np.asarray(stats["mean"]).reshape(3), top.reshape(-1, 3).mean(0) / 255)  # LeRobot's (3, 1, 1) in [0, 1]
