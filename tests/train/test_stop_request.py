"""Ctrl-C in a training: the first one stops it after the step with latest.pt saved, a second one at once; where
Ctrl-C is ignored it stays ignored. A run stopped so and resumed ends as an uninterrupted one."""

import json
import signal
import subprocess
import sys

import pytest
import torch

from stamp_ms.checkpoint import load_checkpoint
from tests.conftest import REPO, ctrl_c
from tests.train.test_faults_training import make_trainer
from train.stop_request import StopRequest


@pytest.fixture
def default_ctrl_c():
    """Python's own Ctrl-C handling, unblocked, whatever pytest was started with; put back after."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    yield
    signal.signal(signal.SIGINT, old)
    signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def test_the_first_ctrl_c_asks_the_second_stops(default_ctrl_c):
    with StopRequest() as stop:
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pytest.fail("the first Ctrl-C raised: StopRequest did not take it")
        assert stop.requested
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back


def test_an_ignored_ctrl_c_stays_ignored_and_ddp_keeps_the_default(default_ctrl_c):
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with StopRequest() as stop:
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        signal.raise_signal(signal.SIGINT)
    assert not stop.requested
    signal.signal(signal.SIGINT, signal.default_int_handler)
    with StopRequest(enabled=False):
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


class CtrlCAtStep3:
    """A trainer pressed Ctrl-C during its step 3, the last step of epoch 0 and of the run."""

    def _optimise(self, batch):
        out = super()._optimise(batch)
        if self.state.step == 2:  # the step under way is the third
            signal.raise_signal(signal.SIGINT)
        return out


@pytest.mark.slow
def test_stopped_at_the_runs_last_epoch_end_resumes_to_the_uninterrupted_end(small_dataset, tmp_path, default_ctrl_c):
    """The stop lands after the last step but before its epoch's end (with its evaluation): the resume ends that epoch."""
    held_out = {"eval_every": 1}
    full = make_trainer(small_dataset, tmp_path / "full", steps=3, **held_out)
    full.train(progress=False)
    stopped_class = type("Stopped", (CtrlCAtStep3, type(full)), {})
    with pytest.raises(KeyboardInterrupt):
        make_trainer(small_dataset, tmp_path / "stopped", steps=3, trainer_class=stopped_class, **held_out).train(progress=False)
    ck = load_checkpoint(tmp_path / "stopped" / "latest.pt")["state"]
    assert (ck["step"], ck["epoch"], ck["batch_in_epoch"]) == (3, 0, 3)
    resumed = make_trainer(small_dataset, tmp_path / "stopped", steps=3, **held_out)
    resumed.load(tmp_path / "stopped" / "latest.pt")
    resumed.train(progress=False)
    assert resumed.state.epoch == full.state.epoch == 1 and resumed.state.history == full.state.history
    for (n, a), b in zip(full.ema.model.state_dict().items(), resumed.ema.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), n


@pytest.mark.slow
def test_ctrl_c_saves_latest_pt_at_the_step_and_resume_goes_on(small_dataset, tmp_path):
    """train/run.py with a loader worker, Ctrl-C to the whole process group as a terminal sends it."""
    out = tmp_path / "run"
    opts = ["--data", small_dataset, "--preset", "tiny", "--batch-size", "32", "--stretch", "16", "--eval-every", "0",
            "--rollout-episodes", "0", "--final-episodes", "0", "--workers", "1", "--out", out]
    r = ctrl_c(["train/run.py", *opts, "--steps", "3000"], when=lambda pid: (out / "metrics.jsonl").is_file())
    assert r.returncode == 130, r.stderr
    state = load_checkpoint(out / "latest.pt")["state"]
    assert 0 < state["step"] < 3000 and f"stopped at step {state['step']} of 3000" in r.stderr
    assert f"--resume to continue from step {state['step']}" in r.stderr and "Traceback" not in r.stderr
    logged = [json.loads(line)["step"] for line in open(out / "metrics.jsonl")]
    r = subprocess.run([sys.executable, "train/run.py", *map(str, opts), "--steps", str(state["step"] + 2), "--resume"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert load_checkpoint(out / "latest.pt")["state"]["step"] == state["step"] + 2
    assert max(logged) <= state["step"]  # nothing was logged past the saved step
