import json
import subprocess
import sys

import numpy as np
import pytest
import zarr

from envs.env_spec import EnvSpec
from stamp_ms.data import WindowConfig, WindowDataset, read_info
from stamp_ms.data.hdf5_format import open_dataset, read_masks
from stamp_ms.errors import StampError
from tests.conftest import REPO, run_cli


def write_dp3_zarr(path, ends=(10, 25), n_points=64, rgb=True):
    rng = np.random.default_rng(0)
    T = ends[-1]
    root = zarr.open(str(path), mode="w")
    pc = rng.uniform(0, 1, (T, n_points, 6 if rgb else 3)).astype(np.float32)
    if rgb:
        pc[..., 3:] *= 255
    root.create_dataset("data/point_cloud", data=pc)
    root.create_dataset("data/state", data=rng.normal(size=(T, 9)).astype(np.float32))
    root.create_dataset("data/action", data=rng.uniform(-1, 1, (T, 4)).astype(np.float32))
    root.create_dataset("meta/episode_ends", data=np.array(ends, dtype=np.int64))
    return pc


@pytest.mark.slow
def test_dp3_zarr_converts_and_trains(tmp_path):
    src = tmp_path / "metaworld_reach_expert.zarr"
    pc = write_dp3_zarr(src)
    out = tmp_path / "reach.h5"
    r = run_cli("convert", "--from", "dp3-zarr", src, "--out", out, "--task", "reach")
    assert r.returncode == 0, r.stderr
    info = read_info(out)
    assert info.num_demos == 2 and info.total == 25 and info.task == "reach"
    ds = WindowDataset(out, WindowConfig(obs_horizon=2, past_actions=1, action_horizon=4), split=None)
    assert len(ds) == 25
    w = ds[10]  # first step of episode 2
    assert np.allclose(w["point_cloud"][1].numpy(), pc[10, :, :3])
    import h5py

    with h5py.File(out, "r") as f:
        assert f["data/demo_1/obs/point_rgb"].dtype == np.uint8
        assert f["data/demo_1/obs/point_rgb"].shape == (15, 64, 3)
    # train/run.py trains on it; DP3's files do not say how to rebuild their camera, so no rollouts, said so
    r = subprocess.run([sys.executable, "train/run.py", "--data", str(out), "--preset", "tiny", "--steps", "2", "--batch-size", "16",
                        "--out", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "no rollout evaluation" in r.stderr and "converted from a DP3 zarr store" in r.stderr and "TypeError" not in r.stderr
    assert (tmp_path / "run" / "latest.pt").exists()
    results = json.loads((tmp_path / "run" / "results.json").read_text())  # the held-out error only: no success rates
    assert "paper_style" not in results and "final_ema" not in results and results["steps"] == 2
    r = subprocess.run([sys.executable, "train/run.py", "--data", str(out), "--preset", "tiny", "--rollout-episodes", "2",
                        "--out", str(tmp_path / "asked")], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 2 and "converted from a DP3 zarr store" in r.stderr and "cannot be rolled out" in r.stderr  # asked for: an error
    assert "TypeError" not in r.stderr
    assert not (tmp_path / "asked").exists()


def test_bad_zarr_and_existing_output_are_refused(tmp_path):
    src = tmp_path / "x.zarr"
    write_dp3_zarr(src, ends=(10, 20, 25))
    zarr.open(str(src), mode="a")["meta/episode_ends"][:] = np.array([10, 30, 25])
    r = run_cli("convert", "--from", "dp3-zarr", src, "--out", tmp_path / "x.h5")
    assert r.returncode == 2 and "episode_ends" in r.stderr and not (tmp_path / "x.h5").exists()
    good = tmp_path / "g.zarr"
    write_dp3_zarr(good)
    existing = tmp_path / "keep.h5"
    existing.write_bytes(b"precious")
    r = run_cli("convert", "--from", "dp3-zarr", good, "--out", existing)
    assert r.returncode == 2 and "left untouched" in r.stderr and existing.read_bytes() == b"precious"
    r = run_cli("convert", "--from", "dp3-zarr", tmp_path / "nope.zarr", "--out", tmp_path / "n.h5")
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_a_file_given_as_a_zarr_store_is_named_in_one_line(tmp_path):
    """zarr's own message for it printed a literal "%r"."""
    src = tmp_path / "noth5.h5"
    src.write_bytes(b"\x89HDF\r\n\x1a\n not a zarr store")
    r = run_cli("convert", "--from", "dp3-zarr", src, "--out", tmp_path / "x.h5")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "%r" not in r.stderr, r.stderr
    assert r.stderr.strip() == f"error: {src} is a file; a DP3 zarr store is a folder (NAME.zarr, holding data/ and meta/) " \
                               "or that folder zipped as a .zip file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["noth5.h5"]


@pytest.mark.parametrize("way,reads", [(["--to", "lerobot"], "a stamp-ms .h5 dataset"), (["--to", "maniskill"], "a stamp-ms .h5 dataset"),
                                       (["--from", "maniskill"], "a ManiSkill trajectory .h5 with its .json beside it")])
def test_a_folder_where_a_file_is_read_is_named_in_one_line(tmp_path, way, reads):
    """h5py's error for a folder spanned lines of its internals (file descriptor, errno, buf, offset ...)."""
    src = tmp_path / "DIR.h5"
    src.mkdir()
    r = run_cli("convert", *way, src, "--out", tmp_path / "out")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip() == f"error: {src} is a folder; {' '.join(way)} reads a file ({reads})"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["DIR.h5"] and not any(src.iterdir())


def test_zarr_with_pickled_objects_is_refused_unread(tmp_path):
    import numcodecs

    src = tmp_path / "hostile.zarr"
    write_dp3_zarr(src)
    marker = tmp_path / "code_ran"
    root = zarr.open(str(src), mode="a")
    del root["data/state"]
    arr = root.create_dataset("data/state", shape=(1,), dtype=object, object_codec=numcodecs.Pickle())
    arr[0] = _Payload(str(marker))
    assert not marker.exists()  # writing pickles it; nothing has run yet
    r = run_cli("convert", "--from", "dp3-zarr", src, "--out", tmp_path / "h.h5")
    assert r.returncode == 2 and "refused unread" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not marker.exists() and not (tmp_path / "h.h5").exists()


class _Payload:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_a_converted_dp3_store_says_why_it_cannot_be_rolled_out(tmp_path):
    """Fifth probe: eval.py and run.py said `(TypeError: ObsConfig.__init__() missing 1 required positional argument:
    'camera'); was its dataset written by datagen/collect.py?` for such a file."""
    src = tmp_path / "reach.zarr"
    write_dp3_zarr(src)
    out = tmp_path / "reach.h5"
    assert run_cli("convert", "--from", "dp3-zarr", src, "--out", out, "--task", "reach").returncode == 0
    with pytest.raises(StampError) as e:
        EnvSpec.from_file(out)  # what a rollout of a checkpoint trained on it reads (EnvSpec.from_config)
    assert str(e.value).startswith(f"{out}: its demos were converted from a DP3 zarr store ({src.resolve()}), which stores no camera")
    assert "cannot be rolled out" in str(e.value) and "TypeError" not in str(e.value)


@pytest.mark.parametrize("way, extra, says", [
    (["--to", "lerobot"], ["--task", "push"], "--task does not apply to --to lerobot: it sets the task of an import"),
    (["--to", "lerobot"], ["--valid-fraction", "0.5"], "--valid-fraction does not apply to --to lerobot: it sets the split an import"),
    (["--to", "maniskill"], ["--suite", "metaworld"], "--suite does not apply to --to maniskill"),
    (["--to", "maniskill"], ["--fps", "10"], "--fps does not apply to --to maniskill: it sets the frame rate the LeRobot"),
    (["--to", "lerobot"], ["--rgb"], "--rgb does not apply to --to lerobot: it sets how the stored states are observed"),
    (["--from", "dp3-zarr"], ["--num-points", "64"], "--num-points does not apply to --from dp3-zarr"),
    (["--from", "dp3-zarr"], ["--replay-envs", "1"], "--replay-envs does not apply to --from dp3-zarr"),  # given, though the default
    (["--from", "dp3-zarr"], ["--fps", "10"], "--fps does not apply to --from dp3-zarr"),
    (["--from", "maniskill"], ["--suite", "adroit"], "--suite does not apply to --from maniskill"),
    (["--from", "maniskill"], ["--device", "cpu"], None),  # applies: parsing passes it on (the input is not a trajectory)
])
def test_an_option_of_another_direction_is_refused_not_ignored(tmp_path, way, extra, says):
    """Fifth probe, P11: `--to lerobot ... --task push` exported reach-v3 with rc 0, --valid-fraction was dropped."""
    src = tmp_path / ("in.zarr" if "dp3-zarr" in way else "in.h5")
    if "dp3-zarr" in way:
        src.mkdir()
    else:
        src.write_bytes(b"refused before it is read")
    r = run_cli("convert", *way, src, "--out", tmp_path / "out", *extra)
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists(), r.stderr
    if says is None:
        assert r.returncode == 2 and "does not apply" not in r.stderr, r.stderr
    else:
        assert r.returncode == 2 and r.stderr.splitlines()[-1].startswith(f"datagen/convert.py: error: {says}"), r.stderr


def test_withheld_defaults_still_apply_where_the_option_belongs(tmp_path):
    """--suite and --valid-fraction have parser defaults of None (to tell given from not given); not given, an import
    still gets metaworld and a tenth held out."""
    src = tmp_path / "reach.zarr"
    write_dp3_zarr(src, ends=tuple(range(3, 31, 3)))  # 10 episodes: 0.1 holds one out
    out = tmp_path / "reach.h5"
    r = run_cli("convert", "--from", "dp3-zarr", src, "--out", out, "--task", "reach")
    assert r.returncode == 0, r.stderr
    assert read_info(out).suite == "metaworld"
    with open_dataset(out) as f:
        assert len(read_masks(f)["valid"]) == 1 and len(read_masks(f)["train"]) == 9
