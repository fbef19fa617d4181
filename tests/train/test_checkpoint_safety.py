"""Loading a checkpoint never runs code: a pickle with a payload is refused before anything executes."""

import os
import subprocess
import sys

import pytest
import torch

from stamp_ms.errors import StampError
from tests.conftest import REPO
from train.trainer import load_checkpoint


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
