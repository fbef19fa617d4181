"""Training windows over the demonstrations, padded at episode edges as the spec says.

For step t of an episode of length T (stamp-spec.md, "Shapes and windows"):
  frames        t-T_o+1 .. t; missing history repeats frame 0, with time index 0
  past_actions  a_{t-k_a} .. a_{t-1}; missing ones are zeros (past_action_mask False)
  actions       a_t .. a_{t+H-1}; past the end the last action repeats (action_pad True),
                as DP3 / Diffusion Policy pad
The HDF5 file is opened once per worker process, on first use, never per item.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from stamp_ms.data.hdf5_format import demo_keys, open_dataset, read_array
from stamp_ms.errors import DatasetError


@dataclass(frozen=True)
class WindowConfig:
    obs_horizon: int = 8  # T_o, current frame included
    past_actions: int = 4  # k_a
    action_horizon: int = 4  # H
    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos")

    def __post_init__(self) -> None:
        if self.obs_horizon < 1 or self.past_actions < 0 or self.action_horizon < 1:
            raise ValueError(f"bad window sizes: {self}")


def window_indices(t: int, length: int, cfg: WindowConfig) -> dict[str, np.ndarray]:
    """Episode step indices (and validity masks) of every part of the window at step t."""
    frames = np.clip(np.arange(t - cfg.obs_horizon + 1, t + 1), 0, None)
    past = np.arange(t - cfg.past_actions, t)
    future = np.arange(t, t + cfg.action_horizon)
    return {
        "frames": frames,
        "past": np.clip(past, 0, None),
        "past_valid": past >= 0,
        "future": np.clip(future, None, length - 1),
        "future_pad": future > length - 1,
    }


class WindowDataset(Dataset):
    """Every step of every selected demo as one training window (stride 1)."""

    def __init__(self, path: str | os.PathLike, cfg: WindowConfig = WindowConfig(), split: str | None = "train") -> None:
        self.path = str(path)
        self.cfg = cfg
        with open_dataset(self.path) as f:
            names = demo_keys(f)
            if split is not None:
                if f"mask/{split}" not in f:
                    raise DatasetError(f"{self.path} has no mask/{split}; splits available: {list(f.get('mask', {}).keys())}")
                chosen = {n.decode() if isinstance(n, bytes) else n for n in f[f"mask/{split}"][()]}
                names = [n for n in names if n in chosen]
            missing = [k for k in cfg.obs_keys if names and f"obs/{k}" not in f[f"data/{names[0]}"]]
            if missing:
                raise DatasetError(f"{self.path} has no obs/{missing[0]}; it has {list(f[f'data/{names[0]}'].get('obs', {}).keys())}")
            self.demos = names
            self.lengths = [int(f[f"data/{n}"].attrs["num_samples"]) for n in names]
        self.index = [(d, t) for d, n in enumerate(self.lengths) for t in range(n)]
        self._file: h5py.File | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.index)

    def _h5(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._file

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_file"] = None  # each DataLoader worker opens its own handle
        return state

    def read_window(self, demo: int, t: int) -> dict[str, np.ndarray]:
        g = self._h5()[f"data/{self.demos[demo]}"]
        idx = window_indices(t, self.lengths[demo], self.cfg)
        out: dict[str, np.ndarray] = {}
        lo, hi = int(idx["frames"][0]), int(idx["frames"][-1]) + 1
        for key in self.cfg.obs_keys:
            block = read_array(g, f"obs/{key}", np.s_[lo:hi])  # one contiguous read
            out[key] = block[idx["frames"] - lo]
        out["timesteps"] = idx["frames"].astype(np.int64)
        a_lo = int(min(idx["past"][0], t)) if self.cfg.past_actions else t
        a_hi = int(idx["future"][-1]) + 1
        acts = read_array(g, "actions", np.s_[a_lo:a_hi])
        past = acts[idx["past"] - a_lo] if self.cfg.past_actions else acts[:0]
        out["past_actions"] = np.where(idx["past_valid"][:, None], past, 0.0).astype(np.float32)
        out["past_action_mask"] = idx["past_valid"]
        out["actions"] = acts[idx["future"] - a_lo].astype(np.float32)
        out["action_pad"] = idx["future_pad"]
        return out

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        demo, t = self.index[i]
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.read_window(demo, t).items()}

    def obs_shape(self, key: str) -> tuple[int, ...]:
        """Shape of one frame of obs/`key` (e.g. (N, 3) for point_cloud)."""
        return tuple(self._h5()[f"data/{self.demos[0]}/obs/{key}"].shape[1:])

    def check_values(self) -> None:
        """Refuse, before any training, a demo whose window arrays are missing, unreadable or hold NaN/inf: NaN trains
        a NaN model without a word, and a damaged chunk would fail hours in. Reads demo by demo (one in memory)."""
        f = self._h5()
        for n in self.demos:
            for key in (*(f"obs/{k}" for k in self.cfg.obs_keys), "actions"):
                read_array(f[f"data/{n}"], key, finite=True)

    def all_actions(self) -> np.ndarray:
        """Every action of the selected demos, for fitting the normaliser."""
        return self._all("actions")

    def all_obs(self, key: str) -> np.ndarray:
        return self._all(f"obs/{key}")

    def _all(self, key: str) -> np.ndarray:
        f = self._h5()
        return np.concatenate([read_array(f[f"data/{n}"], key) for n in self.demos])
