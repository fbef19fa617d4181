"""The demonstration file: robomimic's HDF5 layout plus our metadata (docs/dataset-format.md).

    data/                  attrs: total, env_args (JSON), stamp_ms_* metadata
      demo_K/              attrs: num_samples, seed, success, expert, ...
        actions (T, D_a)  rewards (T,)  dones (T,)  states (T, D_sim)  [final_state (D_sim,)]
        obs/point_cloud (T, N, 3)  obs/agent_pos (T, D_s)  obs/full_state (T, D_f)  [obs/point_rgb]
        [obs/images/<camera> (T, H, W, 3) uint8]
    mask/train, mask/valid  demo names

Files are written to a temporary name and renamed into place, so a reader
never sees a half-written file. This module is the only one that knows the layout: the others read and
write through its functions (data_attrs, demo_group, read_masks, read_array, write_dataset, the one-demo
part files), so a change of layout is a change here.
"""

from __future__ import annotations

import json
import os
import re
import sys
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import h5py
import numpy as np

from stamp_ms.atomic_files import atomic_path
from stamp_ms.errors import DatasetError

FORMAT_VERSION = "1.0"
_DEMO_RE = re.compile(r"^demo_(\d+)$")
_POINTS_PER_CHUNK_FRAMES = 16  # a chunk holds 16 consecutive clouds: a training window is 1-2 chunk reads


@dataclass
class Episode:
    """One demonstration in memory; `obs` maps observation key -> (T, ...) array."""

    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    obs: dict[str, np.ndarray]
    states: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    final_state: np.ndarray | None = None  # the state after the last action (ManiSkill's T+1-th env state)

    def __post_init__(self) -> None:
        t = len(self.actions)
        lengths = {"rewards": len(self.rewards), "dones": len(self.dones), **{f"obs/{k}": len(v) for k, v in self.obs.items()}}
        if self.states is not None:
            lengths["states"] = len(self.states)
        bad = {k: n for k, n in lengths.items() if n != t}
        if bad:
            raise DatasetError(f"episode arrays disagree in length: actions has {t} steps but {bad}")

    @property
    def num_samples(self) -> int:
        return len(self.actions)


@dataclass
class DatasetInfo:
    """What a file says about itself (the `data` group's attributes, decoded)."""

    path: str
    format_version: str
    suite: str
    task: str
    env_args: dict[str, Any]
    config: dict[str, Any]
    extra: dict[str, Any]
    num_demos: int
    total: int


def _chunks(shape: tuple[int, ...]) -> tuple[int, ...]:
    if len(shape) >= 3:  # clouds: whole frames, a few at a time
        return (min(shape[0], _POINTS_PER_CHUNK_FRAMES), *shape[1:])
    return (min(shape[0], 1024), *shape[1:])


def _put(group: h5py.Group, name: str, arr: np.ndarray) -> None:
    arr = np.ascontiguousarray(arr)
    if arr.shape[0] == 0:
        group.create_dataset(name, data=arr)
        return
    group.create_dataset(name, data=arr, chunks=_chunks(arr.shape), compression="gzip", compression_opts=4, shuffle=True)


def _attr(value: Any) -> Any:
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value)
    if value is None:
        return "null"
    return value


def write_episode(group: h5py.Group, ep: Episode) -> None:
    """Write one demo into an (empty) group, with robomimic's keys."""
    _put(group, "actions", ep.actions.astype(np.float32))
    _put(group, "rewards", ep.rewards.astype(np.float32))
    _put(group, "dones", ep.dones.astype(np.uint8))
    if ep.states is not None:
        _put(group, "states", ep.states.astype(np.float64))
    if ep.final_state is not None:
        group.create_dataset("final_state", data=np.asarray(ep.final_state, dtype=np.float64))
    obs = group.create_group("obs")
    for key, arr in ep.obs.items():
        _put(obs, key, arr)
    group.attrs["num_samples"] = ep.num_samples
    for k, v in ep.attrs.items():
        group.attrs[k] = _attr(v)


def decode_attr(v: Any) -> Any:
    """An attribute as written by this module: JSON strings back to objects, numpy scalars to Python."""
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and (v == "null" or (v[:1] and v[:1] in "[{")):
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    if isinstance(v, np.generic):
        return v.item()
    return v


def read_array(demo: h5py.Group, key: str, sel: Any = (), *, finite: bool = False) -> np.ndarray:
    """`demo[key][sel]` (key e.g. "actions" or "obs/point_cloud"), where the faults of a damaged file become a
    DatasetError naming the file, the demo and the array instead of a KeyError or h5py's bare OSError: a missing
    array (an incomplete demo), a chunk that no longer decompresses and, with `finite`, NaN/inf values (which
    would train a NaN model). Names are looked up only on an error: this sits on the training read path."""
    ds = read_dataset(demo, key)
    try:
        arr = ds[sel]
    except OSError as e:  # "Can't synchronously read data (filter returned failure during read)" and kin
        raise _demo_error(demo, f"cannot be read ({e}); the file is corrupt there", key) from e
    if finite and arr.dtype.kind in "fc":
        bad = ~np.isfinite(arr)
        if bad.any():
            whole = isinstance(sel, tuple) and not sel and arr.ndim > 0
            first = f" (first at step {int(np.argwhere(bad)[0][0])})" if whole else ""
            raise _demo_error(demo, f"holds NaN/inf values{first}; training on them gives a NaN model", key)
    return arr


def read_dataset(demo: h5py.Group, key: str) -> h5py.Dataset:
    """The array `demo[key]` unread (for slicing or its shape); a missing one is a DatasetError that says what is there."""
    try:
        return demo[key]
    except KeyError:
        have = sorted(k for k in demo if k != "obs") + [f"obs/{k}" for k in obs_keys(demo)]
        raise _demo_error(demo, f"has no {key} (it has {', '.join(have) or 'no arrays'}); the demo is incomplete") from None


def _demo_error(demo: h5py.Group, problem: str, key: str | None = None) -> DatasetError:
    name = demo.name.rsplit("/", 1)[-1]
    where = f"{name}/{key}" if key else name
    return DatasetError(f"{demo.file.filename}: {where} {problem}. Re-collect the dataset, or drop {name} from it "
                        f"(delete the group data/{name} and its name in mask/train and mask/valid).")


def read_episode(group: h5py.Group, keys: Iterable[str] | None = None) -> Episode:
    keys = list(keys) if keys is not None else obs_keys(group)
    return Episode(
        actions=read_array(group, "actions"),
        rewards=read_array(group, "rewards"),
        dones=read_array(group, "dones"),
        states=read_array(group, "states") if "states" in group else None,
        final_state=read_array(group, "final_state") if "final_state" in group else None,
        obs={k: read_array(group, f"obs/{k}") for k in keys},
        attrs={k: decode_attr(v) for k, v in group.attrs.items()},
    )


def data_attrs(f: h5py.File) -> dict[str, Any]:
    """The file's own attributes (suite, task, config, env_args, provenance, ...), decoded."""
    return {k: decode_attr(v) for k, v in f["data"].attrs.items()}


def demo_attrs(demo: h5py.Group) -> dict[str, Any]:
    """A demo's attributes (num_samples, seed, success, episode_record, ...), decoded."""
    return {k: decode_attr(v) for k, v in demo.attrs.items()}


def demo_group(f: h5py.File, name: str) -> h5py.Group:
    """The group of demo `name` (e.g. "demo_3")."""
    try:
        return f["data"][name]
    except KeyError:
        raise DatasetError(f"{f.filename} has no demo {name}; it has {', '.join(demo_keys(f)) or 'none'}") from None


def demo_at(f: h5py.File, index: int) -> tuple[str, h5py.Group]:
    """The name and group of the `index`-th demo in numeric order, refused with the range there is."""
    keys = demo_keys(f)
    if not 0 <= index < len(keys):
        raise DatasetError(f"{f.filename} has demos 0..{len(keys) - 1}; there is no demo {index}")
    return keys[index], f["data"][keys[index]]


def obs_keys(demo: h5py.Group) -> list[str]:
    """The observation arrays a demo stores, as paths under obs/ (point_cloud, agent_pos, images/corner2, ...)."""
    if "obs" not in demo:
        return []
    keys: list[str] = []
    demo["obs"].visititems(lambda name, node: keys.append(name) if isinstance(node, h5py.Dataset) else None)
    return keys


def has_array(demo: h5py.Group, key: str) -> bool:
    """Whether the demo stores `key` ("states", "obs/point_rgb", ...)."""
    return key in demo


def array_shape(demo: h5py.Group, key: str) -> tuple[int, ...]:
    """The shape of `demo[key]`, without reading it."""
    return tuple(read_dataset(demo, key).shape)


def has_states(demo: h5py.Group, *, with_final: bool = False) -> bool:
    """Whether the demo stores what restores its simulator: the states and the episode record of its reset (and, with
    `with_final`, the state after its last action, which ManiSkill's trajectories hold)."""
    return "states" in demo and "episode_record" in demo.attrs and (not with_final or "final_state" in demo)


def num_samples(demo: h5py.Group) -> int:
    return int(demo.attrs["num_samples"])


def read_masks(f: h5py.File) -> dict[str, list[str]]:
    """The train/valid split, as demo names (a file without one has none). The masks are often edited by hand (the
    errors above say to), so a slip is refused here, where training and inspect read them: a demo in both masks (its
    held-out error would be measured on a demo it trained on), a name listed twice (the mask's count would be wrong),
    or a name with no demo (it would be skipped without a word)."""
    masks = {m: [n.decode() if isinstance(n, bytes) else str(n) for n in f[f"mask/{m}"][()]]
             for m in ("train", "valid") if f"mask/{m}" in f}
    how = (f"Edit mask/train and mask/valid of {f.filename} so that each name is one of its demos (a data/demo_K group) "
           "and in one mask only, once, or collect the dataset again.")
    both = sorted(set(masks.get("train", [])) & set(masks.get("valid", [])), key=_demo_order)
    if both:
        raise DatasetError(f"{f.filename} lists {', '.join(both)} in both mask/train and mask/valid: a held-out demo that also "
                           f"trains makes the held-out error meaningless. {how}")
    for m, names in masks.items():
        twice = sorted((n for n, k in Counter(names).items() if k > 1), key=_demo_order)
        if twice:
            raise DatasetError(f"{f.filename}: mask/{m} lists {', '.join(twice)} more than once, so its count of "
                               f"{len(names)} demos is not the {len(set(names))} it holds. {how}")
    demos = demo_keys(f)
    for m, names in masks.items():
        unknown = sorted(set(names) - set(demos), key=_demo_order)
        if unknown:
            raise DatasetError(f"{f.filename}: mask/{m} names {', '.join(unknown)}, which the file holds no demo for (its "
                               f"demos: {', '.join(demos) or 'none'}); training would skip it without a word. {how}")
    return masks


def _demo_order(name: str) -> tuple[int, str]:
    """demo_2 before demo_10; another name after the demos."""
    m = _DEMO_RE.match(name)
    return (int(m.group(1)), "") if m else (sys.maxsize, name)


def demo_keys(f: h5py.File) -> list[str]:
    """Demo group names in numeric order (demo_2 before demo_10)."""
    return sorted((k for k in f["data"].keys() if _DEMO_RE.match(k)), key=_demo_order)


def open_dataset(path: str | os.PathLike) -> h5py.File:
    """Open a demonstration file read-only, with errors that say what is wrong."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"dataset {p} does not exist; collect one with `python datagen/collect.py --out {p} ...`")
    try:
        f = h5py.File(p, "r")
    except OSError as e:
        raise DatasetError(
            f"{p} is not a readable HDF5 file ({e}); it may be truncated or corrupt. Re-collect it, "
            "or restore it from a copy."
        ) from e
    if "data" not in f or "stamp_ms_format" not in f["data"].attrs:
        f.close()
        raise DatasetError(
            f"{p} is HDF5 but not a stamp-ms dataset (no data group with stamp_ms_format); "
            "convert DP3 zarr data with `python datagen/convert.py`."
        )
    return f


def read_info(path: str | os.PathLike) -> DatasetInfo:
    with open_dataset(path) as f:
        a = data_attrs(f)
        n = len(demo_keys(f))
    known = {"stamp_ms_format", "suite", "task", "env_args", "config", "total"}
    return DatasetInfo(
        path=str(path),
        format_version=str(a["stamp_ms_format"]),
        suite=a.get("suite", ""),
        task=a.get("task", ""),
        env_args=a.get("env_args", {}),
        config=a.get("config", {}),
        extra={k: v for k, v in a.items() if k not in known},
        num_demos=n,
        total=int(a.get("total", 0)),
    )


def content_fingerprint(path: str | os.PathLike) -> str:
    """A SHA-256 of what a file holds (its settings, every demo's arrays and attributes in demo order, the split), not of
    when, by which command or with which packages it was written: a collection made again from the same settings and
    seed has the same fingerprint."""
    import hashlib

    digest = hashlib.sha256()

    def add(name: str, node: h5py.Group | h5py.Dataset) -> None:
        digest.update(name.encode())
        if isinstance(node, h5py.Dataset):
            arr = np.asarray(node[()])
            digest.update(f"{arr.dtype.str}{arr.shape}".encode())
            digest.update(arr.tobytes() if arr.dtype.kind != "O" else repr(arr.tolist()).encode())
        digest.update(json.dumps({k: decode_attr(v) for k, v in sorted(node.attrs.items())}, sort_keys=True, default=str).encode())

    with open_dataset(path) as f:
        settings = {k: v for k, v in f["data"].attrs.items() if k not in ("created", "command", "package_versions")}
        digest.update(json.dumps({k: decode_attr(v) for k, v in sorted(settings.items())}, sort_keys=True, default=str).encode())
        for key in demo_keys(f):
            f[f"data/{key}"].visititems(lambda name, node, key=key: add(f"{key}/{name}", node))
            add(key, f[f"data/{key}"])
        for split in ("train", "valid"):
            add(f"mask/{split}", f[f"mask/{split}"])
    return digest.hexdigest()


def split_masks(names: list[str], valid_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """A deterministic train/valid split of demo names (at least one train demo)."""
    n_valid = min(int(round(valid_fraction * len(names))), max(len(names) - 1, 0))
    order = np.random.default_rng(seed).permutation(len(names))
    valid = sorted((names[i] for i in order[:n_valid]), key=names.index)
    return [n for n in names if n not in valid], valid


def say_if_none_held_out(path: str | os.PathLike, valid_fraction: float) -> None:
    """A note on stderr when --valid-fraction asked for held-out demos and the written file has none (too few demos
    to spare one): training on it then measures no held-out error."""
    with open_dataset(path) as f:
        names, valid = demo_keys(f), len(f["mask/valid"][()])
    if valid_fraction == 0 or valid:
        return
    enough = next((n for n in range(2, 10_001) if split_masks([f"d{i}" for i in range(n)], valid_fraction, 0)[1]), None)
    print(f"note: --valid-fraction {valid_fraction:g} of {len(names)} demo(s) holds out none (it rounds to 0, and at least one "
          f"demo must train), so training on {path} measures no held-out action error and, without rollouts, writes no "
          f"best.pt. Write it again into a new --out with more episodes" + (f" (at least {enough} at this fraction)" if enough else "")
          + " or a larger --valid-fraction to hold one out.", file=sys.stderr)


# ---- one-demo part files: a collection's or a recloud's finished demos, before the whole file is assembled ----


def write_demo_file(path: str | os.PathLike, ep: Episode) -> None:
    """A file holding one demo (group "demo"), written atomically."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        write_episode(f.create_group("demo"), ep)


def write_demo_copy(path: str | os.PathLike, demo: h5py.Group, new_obs: dict[str, np.ndarray], attrs: dict[str, Any],
                    drop: Iterable[str] = ()) -> None:
    """A one-demo file that copies `demo` (its arrays unchanged, not re-encoded) but with the observation arrays
    `new_obs` in place of (or beside) the stored ones, without the observations in `drop`, and with `attrs` added to
    its attributes; written atomically."""
    drop = set(drop) | set(new_obs)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as out:
        group = out.create_group("demo")
        for k, v in demo.attrs.items():
            group.attrs[k] = v
        for k in demo:
            if k != "obs":
                demo.file.copy(demo[k], group, name=k)
        obs = group.create_group("obs")
        for k in obs_keys(demo):
            if k not in drop:
                parent, _, leaf = k.rpartition("/")  # images/<camera> sits in a group of its own
                demo.file.copy(demo[f"obs/{k}"], obs.require_group(parent) if parent else obs, name=leaf)
        for k, arr in new_obs.items():
            _put(obs, k, arr)
        for k, v in attrs.items():
            group.attrs[k] = _attr(v)


@contextmanager
def open_demo_file(path: str | os.PathLike) -> Iterator[h5py.Group]:
    """The demo of a part file, read-only."""
    with h5py.File(path, "r") as f:
        yield f["demo"]


def write_dataset(
    path: str | os.PathLike,
    demos: Iterable[h5py.Group | Episode | Path],
    *,
    suite: str,
    task: str,
    env_args: dict[str, Any],
    config: dict[str, Any],
    extra: dict[str, Any],
    valid_fraction: float = 0.1,
    split_seed: int = 0,
    masks: dict[str, list[str]] | None = None,
) -> int:
    """Write a complete file atomically from demos: existing groups or part files (copied, not re-encoded) or Episodes.

    The split is drawn from `valid_fraction` and `split_seed`, unless `masks` gives it (a file made from another keeps
    that one's). Returns the number of demos. The file appears at `path` only once it is complete.
    """
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            names: list[str] = []
            total = 0
            for demo in demos:
                name = f"demo_{len(names)}"
                if isinstance(demo, Episode):
                    write_episode(data.create_group(name), demo)
                elif isinstance(demo, Path):  # a part file: opened only while its demo is copied
                    with open_demo_file(demo) as g:
                        g.file.copy(g, data, name=name)
                else:
                    demo.file.copy(demo, data, name=name)
                total += int(data[name].attrs["num_samples"])
                names.append(name)
            data.attrs["total"] = total
            data.attrs["env_args"] = json.dumps(env_args)
            data.attrs["stamp_ms_format"] = FORMAT_VERSION
            data.attrs["suite"] = suite
            data.attrs["task"] = task
            data.attrs["config"] = json.dumps(config)
            for k, v in extra.items():
                data.attrs[k] = _attr(v)
            if masks is None:
                train, valid = split_masks(names, valid_fraction, split_seed)
            else:
                train, valid = masks.get("train", []), masks.get("valid", [])
                unknown = sorted(set(train + valid) - set(names))
                if unknown:
                    raise DatasetError(f"the split names demos {unknown} that {path} does not hold ({len(names)} demos)")
            mask = f.create_group("mask")
            mask.create_dataset("train", data=np.array(train, dtype="S"))
            mask.create_dataset("valid", data=np.array(valid, dtype="S"))
            f.flush()
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
    return len(names)
