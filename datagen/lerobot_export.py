"""One of our datasets as a LeRobot v3.0 dataset (parquet, no videos), for LeRobot's loaders and tools.

    DIR/meta/info.json                            fps, robot_type, totals, path templates, features (dtype, shape, names),
                                                  plus "stamp_ms": how the demos were made (config, camera, crop box, seeds)
    DIR/meta/stats.json                           per feature: min, max, mean, std, count, q01 ... q99 over all frames
    DIR/meta/tasks.parquet                        the task string (index "task") -> task_index
    DIR/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, where its frames are, its stats
    DIR/data/chunk-CCC/file-FFF.parquet           one row per step, one row group per episode

The layout and its keys are LeRobot's (`lerobot/datasets/utils.py`, `dataset_metadata.py`, `compute_stats.py`,
codebase v3.0): a feature of shape (1,) is a plain column, others are nested fixed-size lists; a new data file
starts once one passes `data_files_size_in_mb`, never inside an episode. Statistics are LeRobot's
`get_feature_stats(axis=0)`: reduced over every axis but the last, so a cloud's are per coordinate (3,) over
all its points and frames, and `count` counts frames. Means and stds are computed in float64; quantiles are
exact per episode (numpy's inverted CDF, which LeRobot approximates with a 5000-bin histogram) and, for the
dataset, the frame-weighted mean of the episodes', as LeRobot's aggregate_stats pools them.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stamp_ms.atomic_files import atomic_dir, write_failure
from stamp_ms.data.hdf5_format import (
    DatasetInfo,
    array_shape,
    demo_attrs,
    demo_group,
    demo_keys,
    has_array,
    obs_keys,
    open_dataset,
    read_array,
    read_info,
    read_masks,
)
from stamp_ms.errors import DatasetError, StampError
from stamp_ms.provenance import provenance

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # LeRobot's defaults: files per chunk folder, MB per data file
DATA_FILES_SIZE_IN_MB = 100
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's DEFAULT_QUANTILES

# Control steps per second, one stored observation each (1 / the env's dt): metaworld: frame_skip 5 x timestep
# 2.5 ms; adroit (gymnasium-robotics v1): 5 x 2 ms; maniskill: SimConfig.control_freq, 20 for the tabletop
# tasks (a few, e.g. the control suite's, set their own: give --fps).
SUITE_FPS = {"metaworld": 80, "adroit": 100, "maniskill": 20}
_ROBOTS = {"metaworld": "sawyer", "adroit": "adroit_hand"}  # maniskill: env_kwargs["robot_uids"]

# (column, HDF5 array, dtype); a file may lack the _OPTIONAL ones (DP3 conversions: full_state, all: rgb)
_COLUMNS = [("action", "actions", "float32"), ("observation.state", "obs/agent_pos", "float32"),
            ("observation.environment_state", "obs/full_state", "float32"),
            ("observation.point_cloud", "obs/point_cloud", "float32"), ("observation.point_rgb", "obs/point_rgb", "uint8"),
            ("next.reward", "rewards", "float32"), ("next.done", "dones", "bool")]
_OPTIONAL = {"observation.point_rgb", "observation.environment_state"}
_AXES = {"observation.point_cloud": ["points", "xyz"], "observation.point_rgb": ["points", "rgb"]}
IMAGE_PREFIX = "observation.images."  # + camera: obs/images/<camera>, LeRobot's image features (PNG in the parquet)
_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # Hugging Face datasets' Image, as LeRobot reads it
_INDEX_FEATURES = {k: {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
                   for k in ("timestamp", "frame_index", "episode_index", "index", "task_index")}


def export_lerobot(src: Path, out: Path, fps: int | None = None, data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB) -> int:
    """Write `src` (one of our HDF5 datasets) as the LeRobot dataset folder `out`; returns the number of episodes.

    The folder is filled under a temporary name beside `out` and renamed once complete: `out` never holds half a dataset."""
    out = Path(out)
    if out.exists():
        raise StampError(f"{out} already exists; it was left untouched. Choose another --out or delete it first.")
    info = read_info(src)
    fps = fps or SUITE_FPS.get(info.suite)
    if fps is None:
        raise StampError(f"{src} is from suite {info.suite!r}, whose control rate is not known here "
                         f"(known: {', '.join(f'{k} {v} Hz' for k, v in SUITE_FPS.items())}); give it with --fps")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_dir(out) as tmp, open_dataset(src) as f:
            names = demo_keys(f)
            if not names:
                raise DatasetError(f"{src} holds no demos; there is nothing to export")
            features = _features(demo_group(f, names[0]), src)
            episodes, stats, demos = _write_data(tmp, f, names, features, info.task, fps, data_files_size_in_mb)
            _write_meta(tmp, info, f, features, fps, data_files_size_in_mb, episodes, stats, demos)
    except OSError as e:
        raise StampError(write_failure(out, e, f"nothing was written at {out}", "run the same command again")) from e
    print(f"wrote {len(names)} episodes ({episodes[-1]['dataset_to_index']} frames at {fps} fps) of {info.suite}/{info.task} "
          f"as a LeRobot {CODEBASE_VERSION} dataset to {out}")
    return len(names)


# ---- features and statistics ---------------------------------------------------------


def _features(demo: h5py.Group, src: Path) -> dict[str, dict[str, Any]]:
    """The columns this file gives, with LeRobot's dtype / shape / names, from its first demo."""
    features = {}
    for column, key, dtype in _COLUMNS:
        if column in _OPTIONAL and not has_array(demo, key):
            continue
        shape = list(read_array(demo, key, np.s_[:1]).shape[1:]) or [1]  # a missing array: the DatasetError naming it
        prefix = column.rsplit(".", 1)[-1]
        names = _AXES.get(column) or (None if shape == [1] else [f"{prefix}_{i}" for i in range(shape[0])])
        features[column] = {"dtype": dtype, "shape": shape, "names": names}
    if len(features["observation.point_cloud"]["shape"]) != 2 or features["observation.point_cloud"]["shape"][1] != 3:
        raise DatasetError(f"{src}: obs/point_cloud has shape {array_shape(demo, 'obs/point_cloud')}; expected (T, N, 3)")
    for key in obs_keys(demo):
        if key.startswith("images/"):
            features[IMAGE_PREFIX + key.removeprefix("images/")] = {
                "dtype": "image", "shape": list(array_shape(demo, f"obs/{key}")[1:]), "names": ["height", "width", "channels"]}
    return {**features, **_INDEX_FEATURES}


def _source_key(column: str) -> str:
    """The HDF5 array behind a data column."""
    if column.startswith(IMAGE_PREFIX):
        return "obs/images/" + column.removeprefix(IMAGE_PREFIX)
    return next(key for c, key, _ in _COLUMNS if c == column)


def _png_column(frames: np.ndarray) -> pa.Array:
    """(T, H, W, 3) uint8 as LeRobot's image column: one PNG per frame."""
    from PIL import Image

    def png(frame: np.ndarray) -> bytes:
        buf = io.BytesIO()
        Image.fromarray(frame).save(buf, format="PNG")
        return buf.getvalue()

    return pa.array([{"bytes": png(f), "path": None} for f in frames], type=_IMAGE_TYPE)


def _image_stats(frames: np.ndarray, max_frames: int = 100, max_side: int = 96) -> dict[str, np.ndarray]:
    """An episode's per-channel image statistics from a sample, as LeRobot estimates them: at most `max_frames` frames,
    each strided to at most `max_side` pixels a side (a 512-px ManiSkill episode would otherwise take gigabytes);
    `count` stays the episode's frames, which weight the pooling."""
    t, h, w = frames.shape[:3]
    stride = -(-max(h, w) // max_side)
    stats = feature_stats(frames[::-(-t // max_frames), ::stride, ::stride])
    return {**stats, "count": np.array([t])}


def _lerobot_stats(column: str, stats: dict[str, np.ndarray], features: dict[str, dict[str, Any]]) -> dict[str, np.ndarray]:
    """An image's statistics as LeRobot keeps them: per channel, of values in [0, 1], shaped (3, 1, 1)."""
    if features[column]["dtype"] != "image":
        return stats
    return {k: v if k == "count" else (np.asarray(v, np.float64) / 255.0).reshape(-1, 1, 1) for k, v in stats.items()}


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """One episode's statistics of one feature (T, ...), as LeRobot's: over every axis but the last."""
    x = values.reshape(len(values), -1) if values.ndim <= 2 else values.reshape(-1, values.shape[-1])
    wide = x.astype(np.float64)
    return {"min": x.min(axis=0), "max": x.max(axis=0), "mean": wide.mean(axis=0), "std": wide.std(axis=0),
            "count": np.array([len(values)]),
            **{k: np.quantile(wide, q, axis=0, method="inverted_cdf") for k, q in QUANTILES.items()}}


def aggregate_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Episodes' statistics pooled into the dataset's, weighted by frames (LeRobot's aggregate_feature_stats)."""
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)[:, None]
    total = counts.sum()
    pooled = {k: (np.stack([p[k] for p in parts]) * counts).sum(axis=0) / total for k in ("mean", *QUANTILES)}
    spread = np.stack([p["std"] ** 2 + (p["mean"] - pooled["mean"]) ** 2 for p in parts])
    return {"min": np.min([p["min"] for p in parts], axis=0), "max": np.max([p["max"] for p in parts], axis=0),
            "mean": pooled["mean"], "std": np.sqrt((spread * counts).sum(axis=0) / total),
            "count": np.array([int(total)]), **{k: pooled[k] for k in QUANTILES}}


# ---- writing ---------------------------------------------------------------------------


def _column(values: np.ndarray, dtype: str) -> pa.Array:
    """A (T, ...) array as a plain column (shape (1,)) or nested fixed-size lists, without a Python loop."""
    arr = pa.array(np.ascontiguousarray(values, dtype=dtype).reshape(-1))
    for size in reversed(values.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, size)
    return arr


def _write_data(root: Path, f: h5py.File, names: list[str], features: dict[str, dict[str, Any]], task: str, fps: int,
                max_mb: float) -> tuple[list[dict[str, Any]], dict[str, dict[str, np.ndarray]], list[dict[str, Any]]]:
    """Stream the demos into data/ parquet files; returns the episodes' metadata rows, the dataset's stats, the demos' attrs."""
    episodes, per_episode, demos = [], [], []
    writer, chunk, file, file_bytes, start = None, 0, 0, 0, 0
    try:
        for ep, name in enumerate(names):
            demo = demo_group(f, name)
            values = {c: read_array(demo, _source_key(c), finite=True).astype(ft["dtype"] if ft["dtype"] != "image" else np.uint8,
                                                                             copy=False)
                      for c, ft in features.items() if c not in _INDEX_FEATURES}
            shapes = {c: list(v.shape[1:]) or [1] for c, v in values.items()}
            changed = {c: shape for c, shape in shapes.items() if shape != features[c]["shape"]}
            if changed:
                raise DatasetError(f"{f.filename}: {name} has shapes {changed} where {names[0]} has "
                                   f"{ {c: features[c]['shape'] for c in changed} }; a LeRobot feature has one shape")
            t = len(values["action"])
            if t == 0:
                raise DatasetError(f"{f.filename}: {name} has no steps; drop it from the file (data/{name} and its mask entries)")
            frame = np.arange(t, dtype=np.int64)
            values.update(timestamp=(frame / fps).astype(np.float32), frame_index=frame, index=start + frame,
                          episode_index=np.full(t, ep, dtype=np.int64), task_index=np.zeros(t, dtype=np.int64))
            table = pa.table({c: _png_column(values[c]) if ft["dtype"] == "image" else _column(values[c], ft["dtype"])
                              for c, ft in features.items()})
            if writer is not None and (file_bytes + table.nbytes) / 2**20 > max_mb:  # this file is full: the next one
                writer.close()
                writer, file_bytes = None, 0
                chunk, file = (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)
            if writer is None:
                path = root / DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, table.schema, compression="snappy")
            writer.write_table(table)  # one row group per episode
            file_bytes += table.nbytes
            stats = {c: feature_stats(values[c]) if features[c]["dtype"] != "image" else _image_stats(values[c]) for c in features}
            per_episode.append(stats)
            episodes.append({"episode_index": ep, "tasks": [task], "length": t,
                             "data/chunk_index": chunk, "data/file_index": file,
                             "dataset_from_index": start, "dataset_to_index": start + t,
                             **{f"stats/{c}/{k}": v.tolist() for c, s in stats.items()
                                for k, v in _lerobot_stats(c, s, features).items()},
                             "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            demos.append({"demo": name, **{k: v for k, v in demo_attrs(demo).items() if k != "num_samples"}})
            start += t
    finally:
        if writer is not None:
            writer.close()
    return episodes, {c: aggregate_stats([s[c] for s in per_episode]) for c in features}, demos


def _write_meta(root: Path, info: DatasetInfo, f: h5py.File, features: dict[str, dict[str, Any]], fps: int, max_mb: float,
                episodes: list[dict[str, Any]], stats: dict[str, dict[str, np.ndarray]], demos: list[dict[str, Any]]) -> None:
    import pandas as pd  # LeRobot reads tasks.parquet with pandas and looks tasks up in its index

    meta = root / "meta"
    (root / EPISODES_PATH).parent.mkdir(parents=True)
    pd.DataFrame({"task_index": [0]}, index=pd.Index([info.task], name="task")).to_parquet(meta / "tasks.parquet")
    pq.write_table(pa.Table.from_pylist(episodes), root / EPISODES_PATH, compression="snappy")
    serialised = {c: {k: v.tolist() for k, v in _lerobot_stats(c, s, features).items()} for c, s in stats.items()}
    (meta / "stats.json").write_text(json.dumps(serialised, indent=2))
    index = {d["demo"]: i for i, d in enumerate(demos)}
    masks = {split: [index[n] for n in names] for split, names in read_masks(f).items()}  # read_masks: every name a demo
    stamp_ms = {"format_version": info.format_version, "source": str(Path(info.path).resolve()), "suite": info.suite,
                "task": info.task, "env_args": info.env_args, "config": info.config, **info.extra,
                "fps_source": f"{info.suite}'s control rate" if SUITE_FPS.get(info.suite) == fps else "given (--fps)",
                "masks": masks, "episodes": demos, "exported": provenance()}
    (meta / "info.json").write_text(json.dumps({
        "codebase_version": CODEBASE_VERSION, "robot_type": _ROBOTS.get(info.suite) or _robot_uids(info),
        "total_episodes": len(episodes), "total_frames": episodes[-1]["dataset_to_index"], "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": max_mb, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH, "video_path": None, "features": features, "stamp_ms": stamp_ms,
    }, indent=2, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v)))


def _robot_uids(info: DatasetInfo) -> str:
    return str(info.env_args.get("env_kwargs", {}).get("robot_uids") or "unknown")
