"""datagen/recloud.py on real MetaWorld and ManiSkill files: new clouds from the stored states, everything else copied."""

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from datagen.recloud import sha256_of as sha256
from tests.conftest import REPO, run_cli

SOURCE_ARGS = ("--task", "reach", "--episodes", "2", "--max-steps", "50", "--num-points", "128")  # reach needs ~40 steps




def arrays(path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def data_attrs(path, group="data") -> dict:
    with h5py.File(path, "r") as f:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f[group].attrs.items()}


def rate(stdout: str) -> float:
    return float(re.search(r"([\d.]+) (?:env )?steps/s", stdout).group(1))


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("recloud") / "reach.h5"
    r = run_cli("collect", *SOURCE_ARGS, "--out", out)
    assert r.returncode == 0, r.stderr
    return out, sha256(out), r.stdout


@pytest.fixture(scope="module")
def recloud64(source):
    src, _, _ = source
    out = src.with_name("reach_n64.h5")
    r = run_cli("recloud", src, "--out", out, "--num-points", "64")
    assert r.returncode == 0, r.stderr
    return out, r


@pytest.mark.slow
def test_own_settings_reproduce_the_clouds_bit_for_bit(source, tmp_path):
    src, digest, collect_out = source
    out = tmp_path / "same.h5"
    r = run_cli("recloud", src, "--out", out)
    assert r.returncode == 0, r.stderr
    assert "steps/s" in r.stdout and "reclouded 2 of 2 demos" in r.stdout
    print(f"\ncollection: {rate(collect_out):.1f} env steps/s; recloud: {rate(r.stdout):.1f} steps/s")  # pytest -s shows it
    a, b = arrays(src), arrays(out)
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k  # clouds, states, actions, ... and the masks
    for demo in ("data/demo_0", "data/demo_1"):
        assert data_attrs(src, demo) == data_attrs(out, demo)
    sa, oa = data_attrs(src), data_attrs(out)
    assert {k for k in sa if sa[k] != oa.get(k)} <= {"command", "created", "package_versions"}
    assert set(oa) - set(sa) == {"recloud"}
    made = json.loads(oa["recloud"])
    assert made["source_sha256"] == digest and made["source"] == str(src.resolve())
    assert made["source_command"] == sa["command"] and "recloud.py" in oa["command"]
    assert sha256(src) == digest
    again = run_cli("recloud", src, "--out", out)  # a finished recloud is recognised, not redone
    assert again.returncode == 0 and "nothing to do" in again.stdout, again.stderr


@pytest.mark.slow
def test_another_point_count_changes_only_the_clouds(source, recloud64):
    src, digest, _ = source
    out, _ = recloud64
    a, b = arrays(src), arrays(out)
    assert a.keys() == b.keys()
    for k in a:
        if k.endswith("obs/point_cloud"):
            assert b[k].shape == (a[k].shape[0], 64, 3) and b[k].dtype == np.float32
            # farthest-point sampling from the same first point: the 64 are spread over the same crop
            assert np.all(b[k][:, :, 2] >= 0.003 - 1e-6)
        else:
            assert np.array_equal(a[k], b[k]), k
    cfg_a, cfg_b = json.loads(data_attrs(src)["config"]), json.loads(data_attrs(out)["config"])
    assert cfg_b["obs"] == {**cfg_a["obs"], "num_points": 64}
    assert {k: v for k, v in cfg_b.items() if k != "obs"} == {k: v for k, v in cfg_a.items() if k != "obs"}
    oa = data_attrs(out)
    assert oa["num_points"] == 64
    made = json.loads(oa["recloud"])
    assert made["source_sha256"] == digest and made["source_obs"] == cfg_a["obs"]
    assert sha256(src) == digest


@pytest.mark.slow
def test_existing_output_with_other_settings_is_refused(source, recloud64):
    src, digest, _ = source
    out, _ = recloud64
    before = sha256(out)
    r = run_cli("recloud", src, "--out", out, "--num-points", "32")
    assert r.returncode != 0
    assert "already exists and was made with other settings" in r.stderr and "num_points" in r.stderr, r.stderr
    assert sha256(out) == before and sha256(src) == digest
    r = run_cli("recloud", src, "--out", src)  # the input is never the output
    assert r.returncode != 0 and "is the input file" in r.stderr, r.stderr
    assert sha256(src) == digest


def test_replay_options_the_suite_cannot_use_are_refused_before_anything_is_written(source, tmp_path):
    src, digest, _ = source
    out = tmp_path / "new.h5"
    r = run_cli("recloud", src, "--out", out, "--replay-envs", "2")
    assert r.returncode != 0 and "one demo at a time on the CPU" in r.stderr, r.stderr
    r = run_cli("recloud", src, "--out", out, "--device", "cuda")  # parsing refuses it on a machine without CUDA
    assert r.returncode != 0 and ("has no CUDA device" in r.stderr or "one demo at a time" in r.stderr), r.stderr
    assert not list(tmp_path.iterdir()) and sha256(src) == digest


def test_a_camera_the_model_lacks_leaves_no_parts_folder_and_keeps_finished_demos(source, tmp_path):
    """--camera is checked only when the replay builds its environment, after OUT.recloud-parts/ was made: a refusal
    then removes a parts folder that holds nothing but its settings, and keeps one that holds a finished demo."""
    from datagen.recloud import RecloudParts, read_source, recloud_settings
    from stamp_ms.data.hdf5_format import demo_group, open_dataset, write_demo_copy

    src, digest, _ = source
    says = "error: camera 'nosuchcam' is not in this model; cameras: "
    fresh = tmp_path / "fresh"
    r = run_cli("recloud", src, "--out", fresh / "new.h5", "--camera", "nosuchcam")
    assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert list(fresh.iterdir()) == []
    out = tmp_path / "resumed" / "new.h5"
    info = read_source(src)
    parts = RecloudParts(out)
    parts.open(recloud_settings(info, dataclasses.replace(info.cfg.obs, camera="nosuchcam")))  # this command's
    with open_dataset(src) as f:
        write_demo_copy(parts.demo_path(0), demo_group(f, "demo_0"), {}, {})  # a finished demo 0
    settings = (parts.root / "settings.json").read_bytes()
    r = run_cli("recloud", src, "--out", out, "--camera", "nosuchcam")
    assert r.returncode == 2 and says in r.stderr, r.stderr  # same settings: it resumed demo 1, and built the replay
    assert parts.done() == {0} and (parts.root / "settings.json").read_bytes() == settings and not out.exists()
    assert sha256(src) == digest


@pytest.mark.parametrize("array", ["actions", "obs/agent_pos"])
def test_nan_in_a_copied_array_of_the_input_is_refused_before_anything_is_written(source, tmp_path, array):
    """A recloud copies actions, states and the observations it does not render: NaN there is refused up front, with
    the input and the demo named, not copied into a file that inspect_dataset.py and training then refuse."""
    src, _, _ = source
    bad = tmp_path / "nan.h5"
    bad.write_bytes(src.read_bytes())
    with h5py.File(bad, "r+") as f:
        f[f"data/demo_1/{array}"][3, 0] = np.nan
    digest = sha256(bad)
    out = tmp_path / "new.h5"
    r = run_cli("recloud", bad, "--out", out, "--num-points", "64")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"error: {bad}: demo_1/{array} holds NaN/inf values (first at step 3)" in r.stderr, r.stderr
    assert "Re-collect the dataset, or drop demo_1 from it" in r.stderr
    assert list(tmp_path.iterdir()) == [bad] and sha256(bad) == digest


@pytest.mark.parametrize("suite, says", [("adroit", "last substep")])
def test_suites_that_cannot_reproduce_their_observations_are_refused(source, tmp_path, suite, says):
    from datagen.recloud import read_source
    from stamp_ms.errors import StampError

    src, digest, _ = source
    other = tmp_path / f"{suite}.h5"
    other.write_bytes(src.read_bytes())
    with h5py.File(other, "r+") as f:  # the same file, as if that suite had made it
        f["data"].attrs["config"] = json.dumps({**json.loads(f["data"].attrs["config"]), "suite": suite})
    with pytest.raises(StampError, match=f"cannot be reclouded.*{says}"):
        read_source(other)
    assert sha256(src) == digest


def test_file_without_states_missing_or_corrupt_input_is_refused(tmp_path):
    from datagen.recloud import read_source
    from stamp_ms.errors import DatasetError
    from tests.datagen.test_convert import write_dp3_zarr

    zarr_path = tmp_path / "reach_expert.zarr"
    write_dp3_zarr(zarr_path)
    converted = tmp_path / "converted.h5"
    r = run_cli("convert", "--from", "dp3-zarr", zarr_path, "--out", converted, "--task", "reach")
    assert r.returncode == 0, r.stderr
    digest = sha256(converted)
    r = run_cli("recloud", converted, "--out", tmp_path / "new.h5", "--num-points", "32")
    assert r.returncode != 0
    assert "cannot be reclouded: it stores no simulator states" in r.stderr, r.stderr
    assert sha256(converted) == digest and not (tmp_path / "new.h5").exists()
    with pytest.raises(DatasetError, match="does not exist"):
        read_source(tmp_path / "nope.h5")
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(b"not an hdf5 file" * 100)
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        read_source(corrupt)


@pytest.mark.slow
def test_killed_recloud_resumes_with_only_the_missing_demos(source, recloud64, tmp_path):
    from datagen.recloud import RecloudParts

    src, digest, _ = source
    ref, _ = recloud64
    out = tmp_path / "killed.h5"
    proc = subprocess.Popen([sys.executable, "datagen/recloud.py", str(src), "--out", str(out), "--num-points", "64"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    parts = RecloudParts(out)
    deadline = time.time() + 240
    while time.time() < deadline and not (parts.exists() and parts.done()):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = parts.done()
    assert len(done) == 1, done  # killed between its two demos
    assert not out.exists()  # never half-written
    r = run_cli("recloud", src, "--out", out, "--num-points", "64")
    assert r.returncode == 0, r.stderr
    assert "reclouded 1 of 2 demos" in r.stdout, r.stdout
    assert not parts.exists()
    a, b = arrays(ref), arrays(out)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert sha256(src) == digest


@pytest.mark.slow
def test_a_maniskill_file_reclouds_with_its_own_settings_and_with_others(maniskill_dataset, tmp_path):
    """ManiSkill restores a state by kinematics: agent_pos comes back to float32 rounding (the check allows 1e-5) and
    an edge pixel may flip, so with the file's own settings nearly every cloud is bit-equal and every one is the same
    point set within the replay's tolerance; everything but the clouds is copied. (Other observation settings through
    the same replay: tests/envs/test_maniskill_state_replay.py.)"""
    from datagen.replay import CLOUD_TOLERANCE_M, cloud_distance

    src, _ = maniskill_dataset
    digest = sha256(src)
    same = tmp_path / "same.h5"
    r = run_cli("recloud", src, "--out", same)
    assert r.returncode == 0, r.stderr
    a, b = arrays(src), arrays(same)
    assert a.keys() == b.keys()
    clouds = [k for k in a if k.endswith("obs/point_cloud")]
    assert all(np.array_equal(a[k], b[k]) for k in a if k not in clouds)  # actions, states, agent_pos, masks: copied
    frames = [(x, y) for k in clouds for x, y in zip(a[k], b[k])]
    assert sum(np.array_equal(x, y) for x, y in frames) >= 0.95 * len(frames), "most clouds come back bit for bit"
    assert max(cloud_distance(x, y) for x, y in frames) <= CLOUD_TOLERANCE_M
    assert sha256(src) == digest  # the input is only read


@pytest.mark.slow
def test_images_are_added_to_a_stored_file_and_an_unknown_camera_is_named(source, tmp_path):
    src, digest, _ = source
    out = tmp_path / "with_images.h5"
    r = run_cli("recloud", src, "--out", out, "--images", "corner3")
    assert r.returncode == 0, r.stderr
    a, b = arrays(src), arrays(out)
    assert set(b) - set(a) == {"data/demo_0/obs/images/corner3", "data/demo_1/obs/images/corner3"}
    assert all(np.array_equal(a[k], b[k]) for k in a)  # the clouds too: the file's own settings otherwise
    from stamp_ms.data import read_info

    size = read_info(src).config["obs"]
    assert b["data/demo_0/obs/images/corner3"].shape[1:] == (size["height"], size["width"], 3)  # the file's camera size
    again = tmp_path / "images_again.h5"
    assert run_cli("recloud", out, "--out", again).returncode == 0  # a file with images keeps them, re-rendered exactly
    assert np.array_equal(arrays(again)["data/demo_1/obs/images/corner3"], b["data/demo_1/obs/images/corner3"])
    r = run_cli("recloud", src, "--out", tmp_path / "bad.h5", "--images", "corner9")
    assert r.returncode != 0 and "camera 'corner9' is not in this model; cameras: " in r.stderr, r.stderr
    assert sha256(src) == digest and not (tmp_path / "bad.h5").exists()


def test_an_older_recloud_output_is_recognised_not_refused(source, recloud64, tmp_path):
    """A recloud written before an observation field existed (here: its config lacks remove_outliers) is compared with
    that field's default, so the same command says there is nothing to do instead of "other settings"."""
    src, _, _ = source
    made, _ = recloud64
    older = tmp_path / "older.h5"
    older.write_bytes(made.read_bytes())
    with h5py.File(older, "r+") as f:
        config = json.loads(f["data"].attrs["config"])
        del config["obs"]["remove_outliers"]
        f["data"].attrs["config"] = json.dumps(config)
    r = run_cli("recloud", src, "--out", older, "--num-points", "64")
    assert r.returncode == 0 and "nothing to do" in r.stdout, r.stdout + r.stderr
