"""Loading a checkpoint never runs code (a pickle with a payload is refused before anything executes); older formats
migrate where that is exact, else are refused with what to do."""

import os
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


def format1_checkpoint(path, policy: str):
    """A checkpoint as format 1 wrote it: no point normaliser, no horizon_past / fuse_frame / time_index fields."""
    from stamp_ms.models import make_config, make_policy

    cfg = make_config(policy, "tiny", num_points=32, **({"n_action_steps": 4} if policy == "stamp" else {}))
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
    assert policy.cfg.n_action_steps == 4 and policy.cfg.horizon_past == 0
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in weights.items())
    x = torch.randn(5, 32, 3) * 3
    assert torch.equal(policy.point_norm.normalize(x), x)  # identity: the clouds reach the encoder as format 1 fed them


def test_a_format1_baseline_checkpoint_is_refused_with_what_to_do(tmp_path):
    format1_checkpoint(tmp_path / "old.pt", "dp3")
    with pytest.raises(StampError, match="format-1 dp3 checkpoint.*Retrain it with train/run.py"):
        load_checkpoint(tmp_path / "old.pt")
    torch.save({"format": 7, "policy_config": {}}, tmp_path / "future.pt")
    with pytest.raises(StampError, match="not a stamp-ms checkpoint"):
        load_checkpoint(tmp_path / "future.pt")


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

    cfg = make_config(policy, "tiny", num_points=32)
    weights = make_policy(cfg).state_dict()
    torch.save({"format": 2, "policy_config": older_config(cfg), "model": weights, "ema": {"model": weights, "step": 3},
                "dataset": {"config": {}}, "state": {"step": 3}}, tmp_path / "v2.pt")
    migrated, ck = policy_from_checkpoint(tmp_path / "v2.pt")
    assert ck["format"] == 3 and migrated.cfg == cfg  # teacher eval-ema (stamp, dp3) or online (flowpolicy); its condition
    assert all(torch.equal(migrated.state_dict()[k], v) for k, v in weights.items())
