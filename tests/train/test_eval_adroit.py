"""A policy trained on Adroit demos (26-dim actions, 24-dim hand state) is evaluated in Adroit worker processes."""

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO
from tests.train.conftest import tiny_checkpoint

pytestmark = pytest.mark.slow  # trains or runs rollouts: `make test-fast` leaves it out


@pytest.fixture(scope="module")
def adroit_checkpoint(adroit_dataset, tmp_path_factory):
    data, _ = adroit_dataset
    return tiny_checkpoint(data, tmp_path_factory.mktemp("adroit_ckpt"))


def test_eval_runs_adroit_in_two_workers(adroit_checkpoint, tmp_path):
    r = subprocess.run([sys.executable, "train/eval.py", "--ckpt", str(adroit_checkpoint), "--episodes", "1", "--num-envs", "2",
                        "--max-steps", "6", "--json", str(tmp_path / "eval.json"), "--video", str(tmp_path / "videos"), "--quiet"],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "eval.json").read_text())
    assert rep["suite"] == "adroit" and rep["task"] == "hammer" and rep["episodes"] == 1 and rep["complete"] is True
    assert rep["per_episode"][0]["length"] == 6 and 0 <= rep["success_once"] <= 1
    assert len(list((tmp_path / "videos").glob("*.mp4"))) == 1
