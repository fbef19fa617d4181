"""Ctrl-C in a training: the first one stops it after the step with latest.pt saved, a second one at once; where
Ctrl-C is ignored (the study's stages) it stays ignored."""

import signal
import subprocess
import sys
import time

import pytest

from stamp_ms.checkpoint import load_checkpoint
from tests.conftest import REPO
from train.stop_request import StopRequest


def test_the_first_ctrl_c_asks_the_second_stops():
    with StopRequest() as stop:
        signal.raise_signal(signal.SIGINT)
        assert stop.requested
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back


def test_an_ignored_ctrl_c_stays_ignored_and_ddp_keeps_the_default():
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with StopRequest() as stop:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)
        assert not stop.requested
    finally:
        signal.signal(signal.SIGINT, old)
    with StopRequest(enabled=False):
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.slow
def test_ctrl_c_saves_latest_pt_at_the_step_and_resume_goes_on(small_dataset, tmp_path):
    """train/run.py with a loader worker (which ignores Ctrl-C: the training handles it), interrupted once."""
    out = tmp_path / "run"
    opts = ["--data", small_dataset, "--preset", "tiny", "--batch-size", "32", "--stretch", "16", "--eval-every", "0",
            "--rollout-episodes", "0", "--final-episodes", "0", "--workers", "1", "--out", out]
    p = subprocess.Popen([sys.executable, "train/run.py", *map(str, opts), "--steps", "3000"], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (out / "metrics.jsonl").is_file() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)  # the first log line: training is under way
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 130, err
    state = load_checkpoint(out / "latest.pt")["state"]
    assert 0 < state["step"] < 3000 and f"stopped at step {state['step']} of 3000" in err
    assert f"--resume to continue from step {state['step']}" in err and "Traceback" not in err
    r = subprocess.run([sys.executable, "train/run.py", *map(str, opts), "--steps", str(state["step"] + 2), "--resume"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert load_checkpoint(out / "latest.pt")["state"]["step"] == state["step"] + 2
