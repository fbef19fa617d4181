"""Training meets bad data, a diverging loss, another dataset on resume, a kill -9 and a full disk (issue #10).

Each fault gives a StampError/DatasetError that names the problem and what to do (train/run.py: exit 2, no
traceback), and leaves the run's files as an uninterrupted run would have them.
"""

import errno
import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import train.run as train_run
from stamp_ms.checkpoint import load_checkpoint
from stamp_ms.cli import run_main
from stamp_ms.data import WindowConfig, WindowDataset
from stamp_ms.errors import DatasetError, StampError
from stamp_ms.models import make_config
from tests.conftest import REPO, run_cli
from tests.datagen.test_faults_data import assert_clear, corrupt_chunk, damaged_copy, drop_array
from train.trainer import TrainConfig, Trainer

pytestmark = pytest.mark.slow  # trains or runs rollouts: `make test-fast` leaves it out

# small_dataset: one 100-step demo in mask/train; 32-window batches of 16-window stretches: 3 steps per epoch
TINY = ("--preset", "tiny", "--batch-size", "32", "--stretch", "16", "--eval-every", "0", "--rollout-episodes", "0", "--final-episodes", "0")


def train_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "train/run.py", *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=600)


def make_trainer(data, out, steps: int, trainer_class: type[Trainer] = Trainer, **kw) -> Trainer:
    opts = dict(batch_size=32, stretch=16, lr=1e-3, warmup_steps=2, save_every=10**9, eval_every=0, log_every=1) | kw
    tcfg = TrainConfig(data=str(data), out=str(out), steps=steps, **opts)
    return trainer_class(tcfg, make_config("stamp", "tiny"), eval_hook=lambda policy, epoch: {})


def train_demo(path: Path) -> str:
    with h5py.File(path, "r") as f:
        return f["mask/train"][0].decode()


def all_finite(obj) -> bool:
    if isinstance(obj, torch.Tensor):
        return bool(torch.isfinite(obj).all()) if obj.is_floating_point() else True
    if isinstance(obj, dict):
        return all(all_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(all_finite(v) for v in obj)
    return not isinstance(obj, float) or np.isfinite(obj)


# ---- item 4: NaN in the data, a non-finite loss ---------------------------------------------------


@pytest.mark.parametrize("key", ["obs/agent_pos", "obs/point_cloud"])
def test_non_finite_data_is_refused_before_training(small_dataset, tmp_path, key):
    bad = damaged_copy(small_dataset, tmp_path / "nan.h5")
    demo = train_demo(bad)
    with h5py.File(bad, "r+") as f:
        ds = f[f"data/{demo}/{key}"]
        row = ds[37]
        row[...] = np.nan
        ds[37] = row
    r = train_cli("--data", bad, *TINY, "--steps", 2, "--out", tmp_path / "run")
    assert_clear(r, str(bad), f"{demo}/{key} holds NaN/inf values (first at step 37)", "Re-collect")
    assert not (tmp_path / "run" / "latest.pt").exists()


def test_a_non_finite_loss_stops_training_and_keeps_the_last_finite_checkpoint(small_dataset, tmp_path, monkeypatch):
    tr = make_trainer(small_dataset, tmp_path / "run", steps=9, save_every=3)  # latest.pt at steps 3, 6, 9
    real = Trainer.model_loss

    def nan_from_the_fifth_update(self, batch, noise):
        loss, logs = real(self, batch, noise)
        if self.state.step >= 4:
            loss, logs = loss * float("nan"), {**logs, "loss": float("nan")}
        return loss, logs

    monkeypatch.setattr(Trainer, "model_loss", nan_from_the_fifth_update)
    with pytest.raises(StampError, match=r"diverged at step 5: the loss is nan, the gradient norm nan: not finite") as e:
        tr.train(progress=False)
    assert f"{tmp_path / 'run' / 'latest.pt'} keeps step 3, the last finite state" in str(e.value) and "--lr" in str(e.value)
    ck = load_checkpoint(tmp_path / "run" / "latest.pt")
    assert ck["state"]["step"] == 3
    assert all_finite(ck["model"]) and all_finite(ck["ema"]) and all_finite(ck["optimizer"])
    assert all_finite(tr.policy.state_dict())  # the NaN update was never applied
    steps = [json.loads(line)["step"] for line in open(tmp_path / "run" / "metrics.jsonl")]
    assert steps == [1, 2, 3, 4]  # no NaN line logged


# ---- item 5: --resume with another dataset --------------------------------------------------------


@pytest.fixture(scope="module")
def other_dataset(tmp_path_factory) -> Path:
    """reach again, but 3 demos of 50 steps (small_dataset: 2 of 100)."""
    out = tmp_path_factory.mktemp("other_data") / "reach3.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "3", "--max-steps", "50", "--num-points", "128",
                "--valid-fraction", "0.34", "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def test_resume_with_another_dataset_is_refused(small_dataset, other_dataset, tmp_path):
    out = tmp_path / "run"
    r = train_cli("--data", small_dataset, *TINY, "--steps", 3, "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    before = (out / "latest.pt").read_bytes()
    r = train_cli("--data", other_dataset, *TINY, "--steps", 6, "--out", out, "--resume")
    assert_clear(r, "was trained on another dataset", "num_demos: existing 2 vs requested 3",
                 "config.max_steps: existing 100 vs requested 50", f"--data {small_dataset}")
    assert (out / "latest.pt").read_bytes() == before
    # the same dataset at another path is the same dataset
    moved = damaged_copy(small_dataset, tmp_path / "moved.h5")
    make_trainer(moved, out, steps=6, lr=TrainConfig.lr, warmup_steps=TrainConfig.warmup_steps).load(out / "latest.pt")  # TINY's


def test_resume_with_other_training_options_is_refused(small_dataset, tmp_path):
    """A resume continues the run, so the options that decide its batches and optimiser steps must match: a run
    from before --stretch defaulted to 4 is not silently continued with stretches of 4."""
    out = tmp_path / "run"
    make_trainer(small_dataset, out, steps=3).train(progress=False)
    for change, said in (({"stretch": 4}, "stretch: existing 16 vs requested 4"), ({"lr": 2e-3}, "lr: existing 0.001"),
                         ({"seed": 1}, "seed: existing 0 vs requested 1")):
        with pytest.raises(StampError, match=r"(?s)other training options:.*" + re.escape(said)) as e:
            make_trainer(small_dataset, out, steps=6, **change).load(out / "latest.pt")
        assert ("--stretch 16" in str(e.value)) == ("stretch" in change)  # the old default's hint only where it applies
    make_trainer(small_dataset, out, steps=6, save_every=5).load(out / "latest.pt")  # more steps, other save points


def test_a_stamp_run_from_before_the_new_defaults_is_told_how_to_resume(small_dataset, tmp_path):
    """Issue #23 changed STAMP's teacher, Δt and inpainting: a run begun at the old defaults (make demo's, which named
    Δt 0.1) is refused with the options that continue it, and continues with them; another difference gets no hint."""
    out = tmp_path / "run"
    old = {"teacher": "eval-ema", "inpaint_prob": 0.25, "cfm_delta_t": 0.1}
    tcfg = TrainConfig(data=str(small_dataset), out=str(out), steps=3, batch_size=32, stretch=16, lr=1e-3, warmup_steps=2,
                       save_every=10**9, eval_every=0, log_every=1)
    Trainer(tcfg, make_config("stamp", "tiny", **old), eval_hook=lambda p, e: {}).train(progress=False)
    again = lambda **kw: Trainer(replace(tcfg, steps=6), make_config("stamp", "tiny", cfm_delta_t=0.1, **kw),
                                 eval_hook=lambda p, e: {}).load(out / "latest.pt")
    with pytest.raises(StampError, match=re.escape("needs --inpaint-prob 0.25 --teacher eval-ema), or choose another --out")):
        again()
    with pytest.raises(StampError, match="another policy config") as e:
        again(inpaint_prob=0.25, teacher="eval-ema", time_index="window")
    assert "issue #23" not in str(e.value)
    again(inpaint_prob=0.25, teacher="eval-ema")


def test_a_resume_with_fewer_steps_than_trained_is_refused(small_dataset, tmp_path):
    """Probe 5: --steps 2 on a checkpoint at step 3 exited 0, training nothing and rewriting results.json."""
    out = tmp_path / "run"
    assert train_cli("--data", small_dataset, "--out", out, "--steps", "3", *TINY).returncode == 0
    before = (out / "results.json").read_bytes()
    r = train_cli("--data", small_dataset, "--out", out, "--steps", "2", "--resume", *TINY)
    assert r.returncode == 2 and "is at step 3, past the 2 steps these options train" in r.stderr, r.stderr
    assert (out / "results.json").read_bytes() == before


# ---- item 9: log lines past the checkpoint after a kill -9 ----------------------------------------


class Killed(Exception):
    pass


class KilledAfterStep4(Trainer):
    """Dies right after logging step 4, as kill -9 would: nothing is cleaned up or saved (latest.pt holds step 3)."""

    def _log(self, scalars):
        super()._log(scalars)
        if self.state.step == 4:
            raise Killed


def test_resume_after_a_kill_logs_like_an_uninterrupted_run(small_dataset, tmp_path):
    make_trainer(small_dataset, tmp_path / "full", steps=5).train(progress=False)
    with pytest.raises(Killed):  # latest.pt at the end of epoch 1 (step 3: save_minutes=0 saves at every epoch end)
        make_trainer(small_dataset, tmp_path / "killed", steps=5, save_minutes=0, trainer_class=KilledAfterStep4).train(progress=False)
    with open(tmp_path / "killed" / "metrics.jsonl", "a") as fh:
        fh.write('{"step": 5, "epoch": 1, "train/lo')  # and half a line, cut by the kill
    logged = [json.loads(line)["step"] for line in open(tmp_path / "killed" / "metrics.jsonl").readlines()[:-1]]
    assert logged == [1, 2, 3, 4] and load_checkpoint(tmp_path / "killed" / "latest.pt")["state"]["step"] == 3
    resumed = make_trainer(small_dataset, tmp_path / "killed", steps=5)
    resumed.load(tmp_path / "killed" / "latest.pt")
    resumed.train(progress=False)

    def lines(run):
        out = [json.loads(line) for line in open(tmp_path / run / "metrics.jsonl")]
        return [{k: v for k, v in m.items() if k != "train/samples_per_s"} for m in out]

    steps = [m["step"] for m in lines("killed")]
    assert steps == sorted(set(steps)) == [1, 2, 3, 4, 5]
    assert lines("killed") == lines("full")  # losses included: the resumed log is the uninterrupted one
    tb = EventAccumulator(str(tmp_path / "killed" / "tb"))
    tb.Reload()  # TensorBoard hides the killed run's step 4 (purge_step), as a reader of tb/ sees it
    assert [e.step for e in tb.Scalars("train/loss")] == [1, 2, 3, 4, 5]


def test_a_run_killed_before_its_first_checkpoint_starts_again_with_a_clean_log(small_dataset, tmp_path):
    """Killed before any latest.pt (the default saves at step 1000, at evaluations and at the end): the rerun starts
    from step 0, and its log holds each step once, as an uninterrupted run's."""
    make_trainer(small_dataset, tmp_path / "full", steps=5).train(progress=False)
    with pytest.raises(Killed):
        make_trainer(small_dataset, tmp_path / "killed", steps=5, trainer_class=KilledAfterStep4).train(progress=False)
    assert not (tmp_path / "killed" / "latest.pt").exists()
    make_trainer(small_dataset, tmp_path / "killed", steps=5).train(progress=False)
    lines = lambda run: [{k: v for k, v in json.loads(line).items() if k != "train/samples_per_s"}
                         for line in open(tmp_path / run / "metrics.jsonl")]
    assert [m["step"] for m in lines("killed")] == [1, 2, 3, 4, 5] and lines("killed") == lines("full")
    tb = EventAccumulator(str(tmp_path / "killed" / "tb"))
    tb.Reload()
    assert [e.step for e in tb.Scalars("train/loss")] == [1, 2, 3, 4, 5]


def test_a_new_run_into_an_earlier_runs_outputs_without_latest_pt_is_refused(small_dataset, tmp_path):
    """Probe 5: latest.pt deleted to save space, best.pt and results.json kept: a new run there (another policy, even)
    would leave them beside its own, with nothing saying which is whose."""
    out = tmp_path / "run"
    r = train_cli("--data", small_dataset, "--out", out, "--steps", "2", *TINY)
    assert r.returncode == 0, r.stderr
    (out / "latest.pt").unlink()
    (out / "best.pt").write_bytes(b"an earlier run's best weights")
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    r = train_cli("--data", small_dataset, "--out", out, "--steps", "2", "--policy", "dp3", *TINY)
    assert r.returncode == 2 and "holds best.pt and results.json of an earlier run but no latest.pt" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


# ---- item 7: a demo without actions, a corrupt chunk, a full disk ---------------------------------


def test_training_names_a_demo_without_actions(small_dataset, tmp_path):
    bad = damaged_copy(small_dataset, tmp_path / "no_actions.h5")
    demo = train_demo(bad)
    drop_array(bad, f"data/{demo}/actions")
    r = train_cli("--data", bad, *TINY, "--steps", 2, "--out", tmp_path / "run")
    assert_clear(r, str(bad), f"{demo} has no actions", "Re-collect", f"drop {demo}")


def test_training_names_a_corrupt_chunk(small_dataset, tmp_path):
    bad = damaged_copy(small_dataset, tmp_path / "corrupt.h5")
    demo = train_demo(bad)
    corrupt_chunk(bad, f"data/{demo}/obs/point_cloud", chunk=1)  # frames 16..31
    r = train_cli("--data", bad, *TINY, "--steps", 2, "--out", tmp_path / "run")
    assert_clear(r, str(bad), f"{demo}/obs/point_cloud cannot be read", "corrupt", "Re-collect", f"drop {demo}")
    # the readers behind training say the same: a window over the chunk, the normaliser's helpers
    ds = WindowDataset(bad, WindowConfig(8, 4, 4), split="train")
    ds.read_window(0, 10)  # frames 3..10: an intact chunk
    with pytest.raises(DatasetError, match=f"{demo}/obs/point_cloud cannot be read"):
        ds.read_window(0, 20)
    with pytest.raises(DatasetError, match=f"{demo}/obs/point_cloud cannot be read"):
        ds.all_obs("point_cloud")


def test_a_full_disk_while_saving_keeps_the_previous_checkpoint(small_dataset, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    args = ["train/run.py", "--data", str(small_dataset), *TINY, "--save-every", "3", "--out", str(out)]  # latest.pt at 3, 6
    monkeypatch.setattr(sys, "argv", [*args, "--steps", "3"])
    with pytest.raises(SystemExit) as e:
        run_main(train_run.main)
    assert e.value.code == 0
    before = (out / "latest.pt").read_bytes()

    real_save = torch.save

    def onto_a_full_disk(obj, f, *a, **kw):
        """The real torch.save, its bytes sent to /dev/full (every write fails with ENOSPC) instead of to `f`."""
        with open("/dev/full", "wb") as full:
            return real_save(obj, full if hasattr(f, "write") else "/dev/full", *a, **kw)

    monkeypatch.setattr(torch, "save", onto_a_full_disk)
    monkeypatch.setattr(sys, "argv", [*args, "--steps", "6", "--resume"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        run_main(train_run.main)
    err = capsys.readouterr().err
    assert e.value.code == 2, err[-3000:]
    assert "Traceback" not in err
    for words in (f"the disk is full while writing {out / 'latest.pt'} at step 6", "latest.pt is untouched: it holds step 3",
                  "Free space on that disk", "--resume to continue from step 3"):
        assert words in err, (words, err[-3000:])
    assert (out / "latest.pt").read_bytes() == before
    assert not list(out.glob(".tmp-*"))


@pytest.fixture
def small_filesystem(tmp_path):
    """A real 2 MiB filesystem (tmpfs; needs root, as CI has): torch's zip writer meets ENOSPC in the middle of a
    checkpoint, which /dev/full (failing at the first write) does not reproduce."""
    mount = tmp_path / "small"
    mount.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_in_the_middle_of_a_checkpoint_is_a_clear_error(small_dataset, small_filesystem):
    out = small_filesystem / "run"
    r = train_cli("--data", small_dataset, *TINY, "--steps", 2, "--out", out)
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert re.search(rf"the disk is full while writing {re.escape(str(out))}/(best|latest)\.pt at step 2; no .* was written",
                     r.stderr), r.stderr[-3000:]
    assert "Free space on that disk" in r.stderr
    assert not list(out.glob(".tmp-*"))


def test_a_batch_larger_than_the_training_set_is_refused_before_anything_is_written(small_dataset, tmp_path):
    out = tmp_path / "run"
    r = train_cli("--data", small_dataset, *TINY, "--batch-size", 4096, "--steps", 2, "--out", out)
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "fewer than one batch" in r.stderr and "lower --batch-size" in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_while_logging_is_a_clear_error(small_dataset, tmp_path):
    """metrics.jsonl on a full disk (a link to /dev/full: every write fails with ENOSPC)."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.jsonl").symlink_to("/dev/full")
    r = train_cli("--data", small_dataset, *TINY, "--steps", 3, "--out", out)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
    for words in (f"the disk is full while writing the training log ({out / 'metrics.jsonl'}",
                  "no checkpoint was written yet", "Free space on that disk, then run the same command again"):
        assert words in r.stderr, (words, r.stderr[-3000:])
    assert re.search(r"/tb\) at step \d+;", r.stderr), r.stderr[-3000:]  # the first log line (training logs every few steps)


def test_a_full_disk_while_writing_results_says_the_checkpoints_are_complete(small_dataset, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"

    def onto_a_full_disk(path, obj):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(train_run, "write_json_atomic", onto_a_full_disk)
    monkeypatch.setattr(sys, "argv", ["train/run.py", "--data", str(small_dataset), "--preset", "tiny", "--batch-size", "32",
                                      "--eval-every", "0", "--rollout-episodes", "0", "--final-episodes", "1", "--rollout-envs", "1",
                                      "--steps", "3", "--out", str(out)])
    with pytest.raises(SystemExit) as e:
        run_main(train_run.main)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err, err[-3000:]
    for words in (f"the disk is full while writing {out / 'results.json'}", "the checkpoints are complete (latest.pt, step 3)",
                  f"train/eval.py --ckpt {out / 'latest.pt'} --episodes 1 --json {out / 'eval.json'}"):
        assert words in err, (words, err[-3000:])
    assert (out / "latest.pt").exists()
