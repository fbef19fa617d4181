"""Training windows over the demonstrations, padded at episode edges as the spec says.

For step t of an episode of length T (stamp-spec.md, "Shapes and windows"):
  frames        t-T_o+1 .. t; missing history repeats frame 0, with time index 0
  past_actions  a_{t-k_a} .. a_{t-1}; missing ones are zeros (past_action_mask False)
  actions       the H targets a_{t-P} .. a_{t-P+H-1}, P = horizon_past (STAMP 0; DP3 / FlowPolicy 1: a_{t-1} .. a_{t+2});
                outside the episode the first or last action repeats (action_pad True), as DP3 / Diffusion Policy's
                sampler pads every sequence
  point_cloud   with `num_points` below the stored N, each frame's `num_points`-point FPS (stamp_ms/data/points.py),
                chosen once per dataset
The HDF5 file is opened once per worker process, on first use, never per item.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterator

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from stamp_ms.data.hdf5_format import (
    array_shape,
    demo_group,
    demo_keys,
    num_samples,
    obs_keys,
    open_dataset,
    read_array,
    read_masks,
)
from stamp_ms.data.points import subset_index
from stamp_ms.errors import DatasetError


@dataclass(frozen=True)
class WindowConfig:
    obs_horizon: int = 8  # T_o, current frame included
    past_actions: int = 4  # k_a
    action_horizon: int = 4  # H
    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos")
    horizon_past: int = 0  # targets before a_t
    num_points: int | None = None  # points per cloud; None: as stored

    def __post_init__(self) -> None:
        if (self.obs_horizon < 1 or self.past_actions < 0 or self.action_horizon < 1 or self.horizon_past < 0
                or (self.num_points is not None and self.num_points < 1)):
            raise ValueError(f"bad window sizes: {self}")


def window_indices(t: int, length: int, cfg: WindowConfig) -> dict[str, np.ndarray]:
    """Episode step indices (and validity masks) of every part of the window at step t."""
    frames = np.clip(np.arange(t - cfg.obs_horizon + 1, t + 1), 0, None)
    past = np.arange(t - cfg.past_actions, t)
    targets = np.arange(t - cfg.horizon_past, t - cfg.horizon_past + cfg.action_horizon)
    return {
        "frames": frames,
        "past": np.clip(past, 0, None),
        "past_valid": past >= 0,
        "targets": np.clip(targets, 0, length - 1),
        "target_pad": (targets < 0) | (targets > length - 1),
    }


class WindowDataset(Dataset):
    """Every step of every selected demo as one training window (stride 1)."""

    def __init__(self, path: str | os.PathLike, cfg: WindowConfig = WindowConfig(), split: str | None = "train") -> None:
        self.path = str(path)
        self.cfg = cfg
        with open_dataset(self.path) as f:
            names = demo_keys(f)
            if split is not None:
                masks = read_masks(f)
                if split not in masks:
                    raise DatasetError(f"{self.path} has no mask/{split}; splits available: {list(masks)}")
                chosen = set(masks[split])
                names = [n for n in names if n in chosen]
            missing = [k for k in cfg.obs_keys if names and k not in obs_keys(demo_group(f, names[0]))]
            if missing:
                raise DatasetError(f"{self.path} has no obs/{missing[0]}; it has {obs_keys(demo_group(f, names[0]))}")
            self.demos = names
            self.lengths = [num_samples(demo_group(f, n)) for n in names]
            self.cloud_index = self._subset(f) if "point_cloud" in cfg.obs_keys and names else None
        self.index = [(d, t) for d, n in enumerate(self.lengths) for t in range(n)]
        self._file: h5py.File | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.index)

    def _subset(self, f: h5py.File) -> list[np.ndarray] | None:
        """Per demo, (T, num_points) indices into the stored clouds; None when the windows take them as stored.
        Chosen here, in the main process, so that DataLoader workers inherit them instead of sampling each epoch."""
        stored = array_shape(demo_group(f, self.demos[0]), "obs/point_cloud")[1]
        k = self.cfg.num_points
        if k is None or k == stored:
            return None
        if k > stored:
            raise DatasetError(f"{self.path} stores {stored} points per cloud, fewer than the {k} asked for; collect with "
                               f"--num-points {k} or more, or ask for at most {stored}")
        return [subset_index(read_array(demo_group(f, n), "obs/point_cloud"), k) for n in self.demos]

    def read_frames(self, group: h5py.Group, demo: int, key: str, lo: int, hi: int) -> np.ndarray:
        """obs/`key` of steps lo..hi-1 in one contiguous read; clouds subsampled to cfg.num_points."""
        block = read_array(group, f"obs/{key}", np.s_[lo:hi])
        if key == "point_cloud" and self.cloud_index is not None:
            block = np.take_along_axis(block, self.cloud_index[demo][lo:hi, :, None].astype(np.int64), axis=1)
        return block

    def _h5(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file = open_dataset(self.path)
            self._pid = os.getpid()
        return self._file

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_file"] = None  # each DataLoader worker opens its own handle
        return state

    def read_window(self, demo: int, t: int) -> dict[str, np.ndarray]:
        g = demo_group(self._h5(), self.demos[demo])
        idx = window_indices(t, self.lengths[demo], self.cfg)
        out: dict[str, np.ndarray] = {}
        lo, hi = int(idx["frames"][0]), int(idx["frames"][-1]) + 1
        for key in self.cfg.obs_keys:
            out[key] = self.read_frames(g, demo, key, lo, hi)[idx["frames"] - lo]
        out["timesteps"] = idx["frames"].astype(np.int64)
        needed = np.concatenate([idx["past"], idx["targets"]])
        a_lo = int(needed.min())
        acts = read_array(g, "actions", np.s_[a_lo:int(needed.max()) + 1])
        out["past_actions"] = np.where(idx["past_valid"][:, None], acts[idx["past"] - a_lo], 0.0).astype(np.float32)
        out["past_action_mask"] = idx["past_valid"]
        out["actions"] = acts[idx["targets"] - a_lo].astype(np.float32)
        out["action_pad"] = idx["target_pad"]
        return out

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        demo, t = self.index[i]
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.read_window(demo, t).items()}

    def obs_shape(self, key: str) -> tuple[int, ...]:
        """Shape of one stored frame of obs/`key` (e.g. (N, 3) for point_cloud)."""
        return array_shape(demo_group(self._h5(), self.demos[0]), f"obs/{key}")[1:]

    def check_values(self) -> None:
        """Refuse, before any training, a demo whose window arrays are missing, unreadable or hold NaN/inf: NaN trains
        a NaN model without a word, and a damaged chunk would fail hours in. Reads demo by demo (one in memory)."""
        f = self._h5()
        for n in self.demos:
            for key in (*(f"obs/{k}" for k in self.cfg.obs_keys), "actions"):
                read_array(demo_group(f, n), key, finite=True)

    def all_actions(self) -> np.ndarray:
        """Every action of the selected demos, for fitting the normaliser."""
        f = self._h5()
        return np.concatenate([read_array(demo_group(f, n), "actions") for n in self.demos])

    def all_obs(self, key: str) -> np.ndarray:
        """Every frame of obs/`key` of the selected demos, as the windows deliver it (clouds subsampled)."""
        return np.concatenate(list(self._demo_obs(key)))

    def obs_limits(self, key: str) -> np.ndarray:
        """(2 x demos, D): each demo's per-channel min and max of obs/`key`, as `all_obs` gives it. A min/max
        normaliser fitted on these equals one fitted on every value, without holding them all (clouds are large)."""
        flat = (x.reshape(-1, x.shape[-1]) for x in self._demo_obs(key))
        return np.stack([lim for x in flat for lim in (x.min(0), x.max(0))])

    def _demo_obs(self, key: str) -> Iterator[np.ndarray]:
        f = self._h5()
        for d, n in enumerate(self.demos):
            yield self.read_frames(demo_group(f, n), d, key, 0, self.lengths[d])

