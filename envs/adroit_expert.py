"""The DAPG expert policies of hand_dapg (tanh MLPs, state -> action), run in numpy from plain `.npz` weights.

The weights are not part of this project: they are the pre-trained policies of
aravindr93/hand_dapg (Apache License 2.0), taken out of their pickles and saved
as `.npz` archives with no pickled objects, so loading them runs no code.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stamp_ms.errors import StampError

WEIGHTS_ENV_VAR = "STAMP_ADROIT_EXPERTS"
# ../shared/experts/adroit_dapg/ beside the project folder
DEFAULT_WEIGHTS_DIR = Path(__file__).resolve().parents[2] / "shared" / "experts" / "adroit_dapg"
_ORIGIN = (
    "The Adroit experts are the DAPG policies of aravindr93/hand_dapg (dapg/policies/<task>-v0.pickle, Apache-2.0) "
    "converted to plain .npz files, normally in ../shared/experts/adroit_dapg/ beside the project (docs/adroit.md). "
    f"Point the collector at them with --expert-weights PATH (a .npz file or the folder holding them) or ${WEIGHTS_ENV_VAR}."
)


def weights_location(given: str | None = None) -> str:
    """Where the weights are looked for: `given`, else $STAMP_ADROIT_EXPERTS, else the default folder (absolute)."""
    where = given or os.environ.get(WEIGHTS_ENV_VAR) or str(DEFAULT_WEIGHTS_DIR)
    return str(Path(where).expanduser().resolve())


def weights_file(location: str, task: str) -> Path:
    """A folder means its `<task>-v0_dapg_policy.npz`; a file is taken as it is."""
    p = Path(location)
    return p / f"{task}-v0_dapg_policy.npz" if p.is_dir() else p


@dataclass(frozen=True)
class DapgPolicy:
    """x = (obs - in_shift) / (in_scale + 1e-8); tanh after every layer but the last; a = y * out_scale + out_shift."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    log_std: np.ndarray
    in_norm: tuple[np.ndarray, np.ndarray] | None  # (shift, scale); pen's file has none: obs as is
    out_norm: tuple[np.ndarray, np.ndarray] | None

    @classmethod
    def load(cls, path: Path, task: str, obs_dim: int, act_dim: int) -> "DapgPolicy":
        """Read and check one policy file; every problem names the file and where the right one comes from."""
        if not path.is_file():
            raise StampError(f"no DAPG expert weights for adroit/{task}: {path} does not exist. {_ORIGIN}")
        try:
            with np.load(path, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except ValueError as e:  # a pickle, or an archive holding object arrays
            raise StampError(f"{path} needs pickle to load ({e}); only plain .npz arrays are read, "
                             f"because unpickling runs code from the file. {_ORIGIN}") from e
        except (OSError, zipfile.BadZipFile, EOFError) as e:
            raise StampError(f"{path} is not a readable .npz archive ({e}). {_ORIGIN}") from e
        return cls._from_arrays(arrays, path, task, obs_dim, act_dim)

    @classmethod
    def _from_arrays(cls, a: dict[str, np.ndarray], path: Path, task: str, obs_dim: int, act_dim: int) -> "DapgPolicy":
        def bad(what: str) -> StampError:
            return StampError(f"{path} does not fit adroit/{task} (observation {obs_dim}, action {act_dim}): {what}. "
                              f"Is it the {task} policy? {_ORIGIN}")

        n = sum(1 for k in a if k.startswith("W"))
        missing = [k for i in range(n) for k in (f"W{i}", f"b{i}") if k not in a] + [k for k in ("log_std",) if k not in a]
        if n == 0 or missing:
            raise bad(f"keys {missing or ['W0', 'b0']} are missing (found {sorted(a)})")
        weights = tuple(np.asarray(a[f"W{i}"], np.float64) for i in range(n))
        biases = tuple(np.asarray(a[f"b{i}"], np.float64) for i in range(n))
        width = obs_dim
        for i, (w, b) in enumerate(zip(weights, biases)):
            if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
                raise bad(f"layer {i} has W{i} {w.shape} and b{i} {b.shape}, expected W{i} (*, {width}) and a matching bias")
            width = w.shape[0]
        if width != act_dim:
            raise bad(f"the last layer gives {width} actions")
        shapes = {"in_shift": obs_dim, "in_scale": obs_dim, "out_shift": act_dim, "out_scale": act_dim, "log_std": act_dim}
        for k, size in shapes.items():
            if k in a and np.shape(a[k]) != (size,):
                raise bad(f"{k} has shape {np.shape(a[k])}, expected ({size},)")
        def norm(side: str) -> tuple[np.ndarray, np.ndarray] | None:
            keys = (f"{side}_shift", f"{side}_scale")
            if not any(k in a for k in keys):
                return None
            if not all(k in a for k in keys):
                raise bad(f"only one of {keys} is present")
            return np.asarray(a[keys[0]], np.float64), np.asarray(a[keys[1]], np.float64)

        return cls(weights, biases, np.asarray(a["log_std"], np.float64), norm("in"), norm("out"))

    def mean_action(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, np.float64)
        if self.in_norm is not None:
            x = (x - self.in_norm[0]) / (self.in_norm[1] + 1e-8)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = w @ x + b
            if i < len(self.weights) - 1:
                x = np.tanh(x)
        return x if self.out_norm is None else x * self.out_norm[1] + self.out_norm[0]

    def action(self, obs: np.ndarray, rng: np.random.Generator, noise: float = 0.0) -> np.ndarray:
        """The mean action, or with `noise` > 0 a sample of the policy's Gaussian with its std scaled by `noise`."""
        a = self.mean_action(obs)
        if noise > 0:
            a = a + noise * np.exp(self.log_std) * rng.standard_normal(a.shape)
        return a
