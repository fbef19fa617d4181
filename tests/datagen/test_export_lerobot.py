"""`convert.py --to lerobot`: the LeRobot v3.0 folder holds every step of the source, value for value.

LeRobot itself cannot be installed beside our pins, so the export is read back with pyarrow and pandas,
as LeRobot reads it (its loader is a `datasets.Dataset.from_parquet` over data/*/*.parquet).
"""

import json
import shutil

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from datagen.lerobot_export import QUANTILES, export_lerobot
from stamp_ms.data import read_info
from stamp_ms.errors import DatasetError
from tests.conftest import run_cli
from tests.datagen.test_convert import write_dp3_zarr

SOURCE = {"action": "actions", "observation.state": "obs/agent_pos", "observation.environment_state": "obs/full_state",
          "observation.point_cloud": "obs/point_cloud", "observation.point_rgb": "obs/point_rgb",
          "next.reward": "rewards", "next.done": "dones"}
STATS = ("min", "max", "mean", "std", "count", *QUANTILES)


@pytest.fixture(scope="module")
def reach_rgb(tmp_path_factory):
    """Two real 50-step reach demos with coloured 64-point clouds."""
    out = tmp_path_factory.mktemp("lerobot") / "reach.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "2", "--max-steps", "50", "--num-points", "64",
                "--width", "64", "--height", "64", "--rgb", "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def source_columns(src, demo: str, fps: int, start: int, episode: int) -> dict[str, np.ndarray]:
    """What each exported column must hold for one demo, from the HDF5 file directly."""
    with h5py.File(src, "r") as f:
        g = f[f"data/{demo}"]
        cols = {c: g[k][()] for c, k in SOURCE.items() if k in g}
    t = len(cols["action"])
    cols["next.done"] = cols["next.done"].astype(bool)
    return {**cols, "timestamp": (np.arange(t) / fps).astype(np.float32), "frame_index": np.arange(t),
            "episode_index": np.full(t, episode), "index": start + np.arange(t), "task_index": np.zeros(t, dtype=np.int64)}


def column(table: pa.Table, name: str, shape: list[int]) -> np.ndarray:
    """A column as one (T, *shape) array: fixed-size lists flattened, as LeRobot's datasets loader stacks them."""
    arr = table.column(name).combine_chunks()
    for _ in shape if shape != [1] else []:
        arr = arr.flatten()
    return arr.to_numpy(zero_copy_only=False).reshape(len(table), *([] if shape == [1] else shape))


def expected_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    x = values.reshape(len(values), -1) if values.ndim <= 2 else values.reshape(-1, values.shape[-1])
    x = x.astype(np.float64)
    return {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(values)]),
            **{k: np.quantile(x, q, axis=0, method="inverted_cdf") for k, q in QUANTILES.items()}}


def assert_stats(got: dict, want: dict[str, np.ndarray], where: str) -> None:
    for k in STATS:
        g = np.asarray(got[k], dtype=np.float64)
        assert g.shape == want[k].shape, (where, k, g.shape, want[k].shape)
        assert np.allclose(g, want[k], rtol=1e-9, atol=1e-12), (where, k, g, want[k])


def check_export(src, out, fps: int) -> list[dict]:
    """Every file, field, dtype, shape, index and statistic of the export against the source; returns the episode rows."""
    info = read_info(src)
    meta = json.loads((out / "meta/info.json").read_text())
    with h5py.File(src, "r") as f:
        demos = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[1]))
        lengths = [int(f[f"data/{d}"].attrs["num_samples"]) for d in demos]
        seeds = [f[f"data/{d}"].attrs.get("seed") for d in demos]
        train = [demos.index(n.decode()) for n in f["mask/train"][()]]
    total = sum(lengths)
    assert {k: meta[k] for k in ("codebase_version", "fps", "total_episodes", "total_frames", "total_tasks", "chunks_size",
                                 "splits", "data_path", "video_path")} == {
        "codebase_version": "v3.0", "fps": fps, "total_episodes": len(demos), "total_frames": total, "total_tasks": 1,
        "chunks_size": 1000, "splits": {"train": f"0:{len(demos)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None}
    assert meta["robot_type"] == "sawyer"
    features = meta["features"]
    with h5py.File(src, "r") as f:
        g = f[f"data/{demos[0]}"]
        for c, k in SOURCE.items():
            if k not in g:
                assert c not in features
                continue
            dtype = {"dones": "bool", "obs/point_rgb": "uint8"}.get(k, "float32")
            assert features[c]["dtype"] == dtype and features[c]["shape"] == (list(g[k].shape[1:]) or [1]), c
    assert features["observation.point_cloud"]["names"] == ["points", "xyz"]
    assert features["action"]["names"] == [f"action_{i}" for i in range(features["action"]["shape"][0])]
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert features[k] == {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    ours = meta["stamp_ms"]
    assert ours["config"] == info.config and ours["env_args"] == info.env_args and ours["format_version"] == info.format_version
    assert ours.get("camera") == info.extra.get("camera") and ours.get("crop_box") == info.extra.get("crop_box")
    assert [e["demo"] for e in ours["episodes"]] == demos and [e.get("seed") for e in ours["episodes"]] == seeds
    assert ours["masks"]["train"] == train

    tasks = pd.read_parquet(out / "meta/tasks.parquet")
    assert tasks.index.name == "task" and list(tasks.index) == [info.task] and list(tasks["task_index"]) == [0]

    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["episode_index"] for r in rows] == list(range(len(demos)))
    assert [r["length"] for r in rows] == lengths and all(r["tasks"] == [info.task] for r in rows)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    assert [r["dataset_from_index"] for r in rows] == starts.tolist()
    assert [r["dataset_to_index"] for r in rows] == np.cumsum(lengths).tolist()
    assert all(r["meta/episodes/chunk_index"] == 0 and r["meta/episodes/file_index"] == 0 for r in rows)
    assert {k.split("/")[1] for k in rows[0] if k.startswith("stats/")} == set(features)

    everything = {c: [] for c in features}
    files = {}
    for ep, (demo, row) in enumerate(zip(demos, rows, strict=True)):
        path = out / meta["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        files.setdefault(path, pq.read_table(path))
        table = files[path]
        want = source_columns(src, demo, fps, int(starts[ep]), ep)
        mine = table.filter(pc.equal(table["episode_index"], ep))
        assert len(mine) == lengths[ep]
        for c, ft in features.items():
            got = column(mine, c, ft["shape"])
            assert got.dtype == np.dtype(ft["dtype"]), (c, got.dtype)
            assert np.array_equal(got, want[c]), (demo, c)
            everything[c].append(want[c])
            assert_stats({k: row[f"stats/{c}/{k}"] for k in STATS}, expected_stats(want[c]), f"{demo} {c}")
    schema = next(iter(files.values())).schema
    n_points = features["observation.point_cloud"]["shape"][0]
    assert schema.field("observation.point_cloud").type == pa.list_(pa.list_(pa.float32(), 3), n_points)
    assert schema.field("next.done").type == pa.bool_() and schema.field("index").type == pa.int64()
    indices = np.concatenate([column(t, "index", [1]) for t in files.values()])
    assert np.array_equal(np.sort(indices), np.arange(total))  # contiguous, each frame once

    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(features)
    for c, parts in everything.items():
        pooled = expected_stats(np.concatenate(parts))
        per_episode = [expected_stats(p) for p in parts]
        weights = np.array(lengths, dtype=np.float64)[:, None]
        for q in QUANTILES:  # LeRobot pools quantiles as the frame-weighted mean of the episodes'
            pooled[q] = (np.stack([s[q] for s in per_episode]) * weights).sum(0) / weights.sum()
        assert_stats(stats[c], pooled, c)
    return rows


@pytest.mark.slow
def test_collected_dataset_exports_value_for_value(reach_rgb, tmp_path):
    out = tmp_path / "reach-lerobot"
    r = run_cli("convert", "--to", "lerobot", reach_rgb, "--out", out)
    assert r.returncode == 0, r.stderr
    assert "2 episodes (100 frames at 80 fps)" in r.stdout
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == [
        "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/info.json",
        "meta/stats.json", "meta/tasks.parquet"]
    assert not list(tmp_path.glob(".tmp-*"))
    check_export(reach_rgb, out, fps=80)
    stats = json.loads((out / "meta/stats.json").read_text())
    assert len(stats["observation.point_cloud"]["mean"]) == 3  # per coordinate, not per point


def test_variable_lengths_across_data_files_and_fps(tmp_path):
    """Episodes of 10 and 15 steps (a DP3 conversion: no full_state), each in its own data file."""
    zarr_path = tmp_path / "reach.zarr"
    write_dp3_zarr(zarr_path, ends=(10, 25))
    src = tmp_path / "reach.h5"
    assert run_cli("convert", "--from", "dp3-zarr", zarr_path, "--out", src, "--task", "reach").returncode == 0
    out = tmp_path / "split"
    assert export_lerobot(src, out, data_files_size_in_mb=0.001) == 2  # the second episode starts a new file
    rows = check_export(src, out, fps=80)
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [(0, 0), (0, 1)]
    r = run_cli("convert", "--to", "lerobot", src, "--out", tmp_path / "at10", "--fps", "10")
    assert r.returncode == 0, r.stderr
    check_export(src, tmp_path / "at10", fps=10)
    assert json.loads((tmp_path / "at10/meta/info.json").read_text())["stamp_ms"]["fps_source"] == "given (--fps)"


def test_existing_output_and_bad_inputs_are_refused(reach_rgb, tmp_path):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    r = run_cli("convert", "--to", "lerobot", reach_rgb, "--out", out)
    assert r.returncode == 2 and "already exists; it was left untouched" in r.stderr and "Traceback" not in r.stderr
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "precious"

    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not hdf5 at all")
    corrupt = tmp_path / "corrupt.h5"
    shutil.copyfile(reach_rgb, corrupt)
    with h5py.File(corrupt, "r") as f:
        chunk = f["data/demo_1/obs/point_cloud"].id.get_chunk_info(0)
    with open(corrupt, "r+b") as fh:  # the deflate stream of one chunk no longer decodes
        fh.seek(chunk.byte_offset + chunk.size // 2)
        fh.write(b"\xff" * 64)
    r = run_cli("convert", "--to", "lerobot", corrupt, "--out", tmp_path / "out")
    assert r.returncode == 2 and "demo_1/obs/point_cloud cannot be read" in r.stderr and "Traceback" not in r.stderr, r.stderr
    for src, words in [(garbage, "not a readable HDF5 file"), (tmp_path / "missing.h5", "does not exist")]:
        with pytest.raises(DatasetError, match=words):
            export_lerobot(src, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".tmp-*"))  # nothing half-written is left
