"""Training batches built from contiguous stretches of an episode (frame sharing).

STAMP encodes T_o = 8 frames per window; consecutive windows share 7 of them.
A stretch of L consecutive windows needs only L + T_o - 1 distinct frames, so
each item carries its frames once plus `frame_index` (L, T_o) into them; the
policy encodes every frame once per batch. Windows, padding and values are
exactly those of `WindowDataset`, each window once per epoch (tested). A
stretch of 1 is DP3's i.i.d. windows; docs/stretch-study.md compares lengths.

`EpochBatches` fixes the order: epoch e's permutation comes from (seed, e),
every global batch holds `stretches_per_batch` stretches and each DDP rank
takes its equal share, so a run is a pure function of its seed and resumes
exactly from any step.
"""

from __future__ import annotations

import os
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler

from stamp_ms.data.hdf5_format import demo_group, read_array
from stamp_ms.data.window_dataset import WindowConfig, WindowDataset, window_indices
from stamp_ms.errors import StampError


class StretchDataset(WindowDataset):
    """The windows of a split as stretches of `stretch` consecutive windows of one episode (no default: the trainer's
    `TrainConfig.stretch` is the one default)."""

    def __init__(self, path: str | os.PathLike, cfg: WindowConfig, split: str | None, stretch: int) -> None:
        super().__init__(path, cfg, split)
        if stretch < 1:
            raise ValueError(f"stretch must be >= 1, got {stretch}")
        self.stretch = stretch
        # Cut each episode into stretches of `stretch` windows; the last one is shorter, so that an epoch
        # holds every window exactly once (a full-length last stretch would repeat the overlap).
        self.stretches = [(d, s, min(stretch, n - s)) for d, n in enumerate(self.lengths) for s in range(0, n, stretch)]

    def __len__(self) -> int:
        return len(self.stretches)

    @property
    def num_windows(self) -> int:
        return sum(L for _, _, L in self.stretches)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        d, t0, L = self.stretches[i]
        g = demo_group(self._h5(), self.demos[d])
        n, T_o = self.lengths[d], self.cfg.obs_horizon
        lo, hi = max(0, t0 - T_o + 1), t0 + L
        out: dict[str, np.ndarray] = {f"frame_{k}": self.read_frames(g, d, k, lo, hi) for k in self.cfg.obs_keys}
        out["frame_timesteps"] = np.arange(lo, hi, dtype=np.int64)
        idx = [window_indices(t, n, self.cfg) for t in range(t0, t0 + L)]
        out["frame_index"] = np.stack([w["frames"] - lo for w in idx])
        a_lo = max(0, t0 - max(self.cfg.past_actions, self.cfg.horizon_past))
        a_hi = min(n, t0 + L - 1 - self.cfg.horizon_past + self.cfg.action_horizon)
        acts = read_array(g, "actions", np.s_[a_lo:a_hi])
        valid = np.stack([w["past_valid"] for w in idx])
        past = np.stack([acts[w["past"] - a_lo] for w in idx])
        out["past_actions"] = np.where(valid[..., None], past, 0.0).astype(np.float32)
        out["past_action_mask"] = valid
        out["actions"] = np.stack([acts[w["targets"] - a_lo] for w in idx]).astype(np.float32)
        out["action_pad"] = np.stack([w["target_pad"] for w in idx])
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in out.items()}


def collate_stretches(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Concatenate stretches into one batch; frame indices are offset into the joint frame list."""
    out: dict[str, torch.Tensor] = {}
    offsets = np.cumsum([0] + [len(it["frame_timesteps"]) for it in items[:-1]])
    for k in items[0]:
        if k == "frame_index":
            out[k] = torch.cat([it[k] + int(off) for it, off in zip(items, offsets)])
        else:
            out[k] = torch.cat([it[k] for it in items])
    return out


class EpochBatches(Sampler[list[int]]):
    """Deterministic global batches of stretch indices; this rank's share of each."""

    def __init__(self, num_items: int, stretches_per_batch: int, seed: int, rank: int = 0, world_size: int = 1) -> None:
        if stretches_per_batch % world_size:
            raise StampError(f"{stretches_per_batch} stretches per batch do not split evenly over {world_size} processes")
        if num_items < stretches_per_batch:
            raise StampError(f"the training set has {num_items} stretches, fewer than one batch ({stretches_per_batch}); "
                             "lower --batch-size or --stretch, or collect more episodes")
        self.n, self.per_batch, self.seed = num_items, stretches_per_batch, seed
        self.rank, self.world = rank, world_size
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        self.epoch, self.start = epoch, start_batch

    def __len__(self) -> int:
        return self.n // self.per_batch - self.start

    def _order(self, epoch: int) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100_003 + epoch)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self) -> Iterator[list[int]]:
        order = self._order(self.epoch)
        share = self.per_batch // self.world
        for b in range(self.start, self.n // self.per_batch):
            batch = order[b * self.per_batch:(b + 1) * self.per_batch]
            yield batch[self.rank * share:(self.rank + 1) * share]

    def rank_shares(self, epoch: int, b: int) -> list[list[int]]:
        """The stretch indices of global batch `b` of `epoch`, per rank: what every rank's `__iter__` yields there.
        A rank's window count follows from it (stretches differ in length), without communication."""
        batch = self._order(epoch)[b * self.per_batch:(b + 1) * self.per_batch]
        share = self.per_batch // self.world
        return [batch[r * share:(r + 1) * share] for r in range(self.world)]
