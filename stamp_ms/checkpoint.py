"""The checkpoint file: its format, writing it whole, reading it without running code, and migrating older formats.

A checkpoint carries `format` (CKPT_FORMAT). An older one is migrated on load where that is exact (as robomimic's
`update_config` does), else refused with what to do (`migrate_checkpoint`).
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch

from stamp_ms.atomic_files import atomic_path
from stamp_ms.data import DatasetInfo
from stamp_ms.errors import StampError
from stamp_ms.models import Policy, PolicyConfig, make_policy

CKPT_FORMAT = 3  # 2: a point-cloud normaliser in the policy; DP3-protocol baselines (issue #9). 3: the condition
# switch and the teacher's own EMA (issue #23; what format 2 called teacher "ema" is "eval-ema")


def checkpoint_dataset(info: DatasetInfo) -> dict[str, Any]:
    """The dataset's metadata a checkpoint carries: how to rebuild its environment (and its episode length),
    and its identity for --resume."""
    return {"path": info.path, "suite": info.suite, "task": info.task, "env_args": info.env_args,
            "config": info.config, "num_demos": info.num_demos, "total_steps": info.total}


def dataset_identity(d: dict[str, Any]) -> dict[str, Any]:
    """What makes two datasets the same for --resume: not the path (a moved file is the same data)."""
    return {k: d.get(k) for k in ("suite", "task", "config", "num_demos")}


class WriteErrorMemo:
    """A binary file whose first failed write is remembered: torch.save's zip writer reports a full disk as
    RuntimeError("unexpected pos"), and the OSError behind it is what the user needs to read."""

    def __init__(self, fh: Any) -> None:
        self._fh, self.error = fh, None

    def write(self, data: Any) -> int:
        try:
            return self._fh.write(data)
        except OSError as e:
            self.error = self.error or e
            raise

    def flush(self) -> None:
        self._fh.flush()

    def tell(self) -> int:
        return self._fh.tell()


def write_checkpoint(ck: dict[str, Any], path: Path) -> None:
    """Write `ck` to `path` atomically (the old file stays until the new one is whole). A failed write raises its
    OSError, also where torch's zip writer reports it as RuntimeError("unexpected pos")."""
    fh = None
    try:
        with atomic_path(path) as tmp, open(tmp, "wb") as raw:
            fh = WriteErrorMemo(raw)
            torch.save(ck, fh)
    except RuntimeError:
        if fh is None or fh.error is None:
            raise
        raise fh.error from None


# What torch.save writes first: a zip archive (its format since torch 1.6), or the pickled magic number of its legacy
# format. A file that starts otherwise is no PyTorch file at all, and its bytes must not reach an unpickler, whose
# error for them (a "disallowed" opcode in random bytes) would misreport it as one that could run code.
TORCH_FILE_STARTS = (b"PK\x03\x04", b"\x80\x02\x8a\x0a")


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint without running code: `weights_only=True` unpickles tensors and plain data only
    (all a stamp-ms checkpoint holds), so a file carrying other objects is refused, never executed."""
    p = Path(path)
    if not p.exists():
        raise StampError(f"checkpoint {p} does not exist")
    try:
        with open(p, "rb") as fh:
            start = fh.read(4)
    except OSError as e:
        raise StampError(f"checkpoint {p} cannot be read ({e.strerror or e})") from e
    if start not in TORCH_FILE_STARTS:
        raise StampError(f"{p} is not a PyTorch checkpoint file (corrupt, or another kind of file); give latest.pt or "
                         "best.pt written by train/run.py")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise StampError(f"{p} was refused: it holds Python objects other than tensors and plain data, and loading "
                         "it could run code. stamp-ms checkpoints never do; use one written by train/run.py.") from e
    except Exception as e:  # torch raises several types for a damaged file
        raise StampError(f"{p} is not a readable checkpoint ({type(e).__name__}: {e}); it may be truncated") from e
    fmt = ck.get("format") if isinstance(ck, dict) else None
    if isinstance(fmt, int) and not isinstance(fmt, bool) and fmt > CKPT_FORMAT:
        raise StampError(f"{p} was written in checkpoint format {fmt}, newer than this code's format {CKPT_FORMAT}: "
                         "update stamp-ms (git pull, then make setup) to read it")
    if fmt not in (1, 2, CKPT_FORMAT) or "policy_config" not in ck:
        raise StampError(f"{p} is not a stamp-ms checkpoint (format {CKPT_FORMAT})")
    return migrate_checkpoint(ck, p)


# The fields an older format did not carry, at the values its code used. Pinned here rather than taken from today's
# defaults, which a study may change (issue #23): an old checkpoint must go on computing what it computed.
FORMAT1_IMPLIED: dict[str, Any] = {"horizon_past": 0, "fuse_frame": True, "time_index": "absolute"}  # format-1 stamp
FORMAT2_IMPLIED: dict[str, Any] = {"teacher_decay": 0.95, "cfm_segment_weights": []}  # unused by format 2's teachers


def migrate_checkpoint(ck: dict[str, Any], path: Path) -> dict[str, Any]:
    """An older checkpoint in the current format, as robomimic's `update_config` does, where that is exact; else refused."""
    old = ck["format"]
    if ck["format"] == 1:
        ck = _format1_to_2(ck, path)
    if ck["format"] == 2:
        ck = _format2_to_3(ck)
    if old != CKPT_FORMAT:
        ck = {**ck, "policy_config": PolicyConfig.from_dict(ck["policy_config"]).to_dict()}  # validated, as written now
    return ck


def _format1_to_2(ck: dict[str, Any], path: Path) -> dict[str, Any]:
    """Format 1 had no point-cloud normaliser and built the baselines another way (a fuse layer, a horizon from a_t).
    A format-1 stamp is exact in format 2: an identity point normaliser (low -1, high 1) and the new config fields at
    the values format 1 used (FORMAT1_IMPLIED) compute what it computed. A format-1 dp3 / flowpolicy is not the published baseline and its weights
    do not fit the current one: it is refused."""
    policy = ck["policy_config"].get("policy")
    if policy != "stamp":
        raise StampError(f"{path} is a format-1 {policy} checkpoint, written before {policy} followed its own repository "
                         "(per-frame features concatenated, a horizon from a_{t-1}, 512 points, point normalisation); "
                         "its weights do not fit the current model. Retrain it with train/run.py.")
    identity = {"point_norm.low": -torch.ones(3), "point_norm.high": torch.ones(3)}
    config = {**FORMAT1_IMPLIED, **ck["policy_config"]}
    return {**ck, "format": 2, "policy_config": config, "model": {**ck["model"], **identity}, "ema": {**ck["ema"], "model": {**ck["ema"]["model"], **identity}}}


def _format2_to_3(ck: dict[str, Any]) -> dict[str, Any]:
    """Format 2's teacher "ema" was the evaluation EMA ("eval-ema" now), and the policy's name chose its condition
    (stamp the memory, the baselines the concatenated tokens): both written out, the weights unchanged, exact."""
    config = {**FORMAT2_IMPLIED, **ck["policy_config"]}
    if config.get("teacher") == "ema":
        config["teacher"] = "eval-ema"
    config.setdefault("condition", "memory" if config.get("policy") == "stamp" else "concat")
    return {**ck, "format": 3, "policy_config": config}


def policy_from_checkpoint(path: str | os.PathLike, use_ema: bool = True) -> tuple[Policy, dict[str, Any]]:
    """The policy a checkpoint holds, in eval mode (its EMA weights unless `use_ema` is False), and the checkpoint.
    Weights that do not fit its config, or hold NaN/inf, are refused: a NaN policy would run whole evaluations of
    NaN actions and report them as failed episodes."""
    ck = load_checkpoint(path)
    cfg = PolicyConfig.from_dict(ck["policy_config"])
    policy = make_policy(cfg)
    which = "EMA" if use_ema else "raw"
    try:
        policy.load_state_dict(ck["ema"]["model"] if use_ema else ck["model"])
    except (KeyError, TypeError, RuntimeError) as e:  # missing, not a dict, or names/shapes that do not fit
        detail = " ".join(str(e).split())  # load_state_dict's message spans lines
        raise StampError(f"{path}: its {which} weights do not fit its policy_config ({type(e).__name__}: "
                         f"{detail[:300]}); the file is corrupt or was edited. Use another checkpoint.") from e
    bad = [name for name, t in policy.state_dict().items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise StampError(f"{path}: its {which} weights hold NaN or inf ({len(bad)} tensors, e.g. {bad[0]}): the training "
                         "diverged or the file is corrupt. Use another checkpoint (best.pt, or one from a training that "
                         "did not diverge, e.g. with a lower --lr).")
    return policy.eval(), ck
