"""Loading a checkpoint never runs code (a pickle with a payload is refused before anything executes); older formats
migrate where that is exact, else are refused with what to do."""

import os
import pickle
import re
import subprocess
import sys

import pytest
import torch

from stamp_ms.checkpoint import load_checkpoint
from stamp_ms.errors import StampError
from tests.conftest import REPO


class _Payload:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture()
def hostile(tmp_path):
    marker = tmp_path / "code_ran"
    path = tmp_path / "latest.pt"
    torch.save({"format": "stamp-ms-checkpoint", "policy_config": {}, "model": _Payload(str(marker))}, path)
    return path, marker


def test_load_checkpoint_refuses_a_payload(hostile):
    path, marker = hostile
    with pytest.raises(StampError, match="refused.*could run code"):
        load_checkpoint(path)
    assert not marker.exists()


def test_a_plain_pickle_with_a_payload_is_refused_unrun(tmp_path):
    """Not torch.save's zip: a pickle (as pickle.dump writes it) never reaches an unpickler."""
    marker, path = tmp_path / "code_ran", tmp_path / "latest.pt"
    path.write_bytes(pickle.dumps({"format": 3, "model": _Payload(str(marker))}))
    with pytest.raises(StampError, match="not a PyTorch checkpoint file"):
        load_checkpoint(path)
    assert not marker.exists()


def half_an_hdf5_file(path):
    import h5py
    import numpy as np

    with h5py.File(path.with_suffix(".h5"), "w") as f:
        f.create_dataset("data/demo_0/actions", data=np.random.default_rng(0).normal(size=(500, 4)))
    path.write_bytes(path.with_suffix(".h5").read_bytes()[:8000])


@pytest.mark.parametrize("make", [lambda p: p.write_text("hello, not a checkpoint\n"), lambda p: p.write_text("c" * 100),
                                  lambda p: p.write_bytes(b""), half_an_hdf5_file], ids=["text", "c-text", "empty", "half-h5"])
def test_a_file_of_another_kind_is_not_called_one_that_could_run_code(tmp_path, make):
    """A text file or half an .h5 file is no PyTorch file: said so, not "loading it could run code" (what torch's
    weights-only unpickler said of the random opcodes in its bytes)."""
    path = tmp_path / "latest.pt"
    make(path)
    with pytest.raises(StampError, match=r"latest.pt is not a PyTorch checkpoint file \(corrupt, or another kind of file\)") as e:
        load_checkpoint(path)
    assert "could run code" not in str(e.value)


def current_checkpoint(path, **changes):
    """A checkpoint as format 3 writes it (a tiny STAMP's real weights, raw and EMA), with `changes` over it."""
    from stamp_ms.checkpoint import CKPT_FORMAT
    from stamp_ms.models import make_config, make_policy

    cfg = make_config("stamp", "tiny", num_points=32)
    weights = make_policy(cfg).state_dict()
    ck = {"format": CKPT_FORMAT, "policy_config": cfg.to_dict(), "model": weights, "ema": {"model": dict(weights), "step": 3},
          "dataset": {"config": {}}, "state": {"step": 3}}
    torch.save({**ck, **changes}, path)
    return weights


def test_a_newer_format_says_to_update(tmp_path):
    current_checkpoint(tmp_path / "future.pt", format=99)
    with pytest.raises(StampError, match="written in checkpoint format 99, newer than this code's format 3: update stamp-ms"):
        load_checkpoint(tmp_path / "future.pt")


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_weights_holding_nan_or_inf_are_refused(tmp_path, bad):
    """A diverged training's EMA: refused where the policy is built, naming the weights used; the finite raw ones load."""
    from stamp_ms.checkpoint import policy_from_checkpoint

    weights = current_checkpoint(tmp_path / "x.pt")
    ema = {k: torch.full_like(v, bad) if v.is_floating_point() else v for k, v in weights.items()}
    current_checkpoint(tmp_path / "diverged.pt", ema={"model": ema, "step": 3})
    with pytest.raises(StampError, match=r"diverged.pt: its EMA weights hold NaN or inf \(\d+ tensors.*Use another checkpoint"):
        policy_from_checkpoint(tmp_path / "diverged.pt")
    policy, _ = policy_from_checkpoint(tmp_path / "diverged.pt", use_ema=False)
    assert all(torch.isfinite(t).all() for t in policy.state_dict().values() if t.is_floating_point())
    name = next(k for k, v in weights.items() if v.is_floating_point() and v.numel() > 1)
    one = dict(weights)
    one[name] = one[name].clone()
    one[name].view(-1)[1] = bad  # one value of one tensor is enough
    current_checkpoint(tmp_path / "one.pt", model=one)
    with pytest.raises(StampError, match=f"its raw weights hold NaN or inf \\(1 tensors, e.g. {re.escape(name)}\\)"):
        policy_from_checkpoint(tmp_path / "one.pt", use_ema=False)


def test_weights_that_do_not_fit_the_config_are_refused(tmp_path):
    from stamp_ms.checkpoint import policy_from_checkpoint

    weights = current_checkpoint(tmp_path / "x.pt")
    name = next(iter(weights))
    current_checkpoint(tmp_path / "edited.pt", ema={"model": {k: v for k, v in weights.items() if k != name}})
    with pytest.raises(StampError, match=f"edited.pt: its EMA weights do not fit its policy_config.*{re.escape(name)}"):
        policy_from_checkpoint(tmp_path / "edited.pt")
    current_checkpoint(tmp_path / "no-ema.pt", ema={})
    with pytest.raises(StampError, match="EMA weights do not fit"):
        policy_from_checkpoint(tmp_path / "no-ema.pt")


def test_eval_cli_refuses_a_payload(hostile):
    path, marker = hostile
    r = subprocess.run([sys.executable, "train/eval.py", "--ckpt", str(path), "--episodes", "1"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "refused" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not marker.exists()


def older_config(cfg) -> dict:
    """A config as format 2 wrote it: no condition, teacher_decay or segment weights; its teacher "ema" was the evaluation EMA."""
    return {**{k: v for k, v in cfg.to_dict().items() if k not in ("condition", "teacher_decay", "cfm_segment_weights")},
            "teacher": "ema" if cfg.teacher == "eval-ema" else cfg.teacher}


SPEC_STAMP = {"teacher": "eval-ema", "cfm_delta_t": 0.01, "inpaint_prob": 0.25}  # STAMP's defaults before issue #23


def format1_checkpoint(path, policy: str):
    """A checkpoint as format 1 wrote it: no point normaliser, no horizon_past / fuse_frame / time_index fields."""
    from stamp_ms.models import make_config, make_policy

    cfg = make_config(policy, "tiny", num_points=32, **({"n_action_steps": 4, **SPEC_STAMP} if policy == "stamp" else {}))
    weights = {k: v for k, v in make_policy(cfg).state_dict().items() if not k.startswith("point_norm.")}
    config = {**older_config(cfg), "teacher": "ema"}
    config = {k: v for k, v in config.items() if k not in ("horizon_past", "fuse_frame", "time_index")}
    torch.save({"format": 1, "policy_config": config, "model": weights, "ema": {"model": weights, "step": 3},
                "dataset": {"config": {}}, "state": {"step": 3}}, path)
    return weights


def test_a_format1_stamp_checkpoint_migrates_exactly(tmp_path):
    from stamp_ms.checkpoint import CKPT_FORMAT, policy_from_checkpoint

    weights = format1_checkpoint(tmp_path / "old.pt", "stamp")
    policy, ck = policy_from_checkpoint(tmp_path / "old.pt")
    assert ck["format"] == CKPT_FORMAT == 3 and ck["policy_config"]["time_index"] == "absolute"
    assert (ck["policy_config"]["teacher"], ck["policy_config"]["condition"]) == ("eval-ema", "memory")
    assert (policy.cfg.cfm_delta_t, policy.cfg.inpaint_prob) == (0.01, 0.25)  # its own, not today's defaults
    assert policy.cfg.n_action_steps == 4 and policy.cfg.horizon_past == 0
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in weights.items())
    x = torch.randn(5, 32, 3) * 3
    assert torch.equal(policy.point_norm.normalize(x), x)  # identity: the clouds reach the encoder as format 1 fed them


def test_a_format1_baseline_checkpoint_is_refused_with_what_to_do(tmp_path):
    format1_checkpoint(tmp_path / "old.pt", "dp3")
    with pytest.raises(StampError, match="format-1 dp3 checkpoint.*Retrain it with train/run.py"):
        load_checkpoint(tmp_path / "old.pt")
    torch.save({"format": "stamp-ms", "policy_config": {}}, tmp_path / "foreign.pt")
    with pytest.raises(StampError, match="not a stamp-ms checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")


@pytest.mark.parametrize("old", [1, 2])
def test_an_old_format_takes_no_field_from_todays_defaults(tmp_path, old):
    """Every field an old format lacks gets the value that format used (FORMAT*_IMPLIED), never today's default:
    the diagnosis study may change STAMP's defaults, and an old checkpoint must still compute what it computed."""
    from dataclasses import fields

    from stamp_ms.checkpoint import _format1_to_2, _format2_to_3
    from stamp_ms.models import PolicyConfig, make_config

    if old == 1:
        format1_checkpoint(tmp_path / "old.pt", "stamp")
        ck = _format1_to_2(torch.load(tmp_path / "old.pt", weights_only=True), tmp_path / "old.pt")
    else:
        ck = {"format": 2, "policy_config": older_config(make_config("stamp", "tiny"))}
    config = _format2_to_3(ck)["policy_config"]
    assert {f.name for f in fields(PolicyConfig)} - set(config) == set()
    assert (config["time_index"], config["horizon_past"], config["teacher_decay"]) == ("absolute", 0, 0.95)


@pytest.mark.parametrize("policy", ["stamp", "flowpolicy", "dp3"])
def test_a_format2_checkpoint_migrates_exactly(tmp_path, policy):
    """Issue #23: format 2's teacher "ema" was the evaluation EMA and the policy's name chose its condition; format 3
    writes both out, and the weights load unchanged into the same network."""
    from stamp_ms.checkpoint import policy_from_checkpoint
    from stamp_ms.models import make_config, make_policy

    # format 2's stamp and dp3 trained with the evaluation EMA as teacher (its "ema"), flowpolicy online
    cfg = make_config(policy, "tiny", num_points=32, **{"stamp": SPEC_STAMP, "dp3": {"teacher": "eval-ema"}}.get(policy, {}))
    weights = make_policy(cfg).state_dict()
    torch.save({"format": 2, "policy_config": older_config(cfg), "model": weights, "ema": {"model": weights, "step": 3},
                "dataset": {"config": {}}, "state": {"step": 3}}, tmp_path / "v2.pt")
    migrated, ck = policy_from_checkpoint(tmp_path / "v2.pt")
    assert ck["format"] == 3 and migrated.cfg == cfg  # its teacher and its condition
    assert all(torch.equal(migrated.state_dict()[k], v) for k, v in weights.items())
