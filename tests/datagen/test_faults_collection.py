"""Faults around collection and outputs: one writer per output, no orphan workers, no stale temp files, no traceback."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from datagen.collection import CollectConfig, PartsDir, run_expert_episode
from envs import make_env, suite_class
from stamp_ms.atomic_files import sweep_stale_temps, write_text_atomic
from stamp_ms.errors import StampError
from stamp_ms.output_lock import exclusive_output, lock_path
from tests.conftest import REPO, ctrl_c, run_cli

REACH = ("--task", "reach", "--max-steps", "100")


def _wait_for(cond, timeout=240.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.2)
    return False


@pytest.mark.slow
def test_second_collection_into_the_same_output_refuses_at_once(tmp_path):
    out = tmp_path / "two.h5"
    first = subprocess.Popen([sys.executable, "datagen/collect.py", *REACH, "--episodes", "3", "--out", str(out)], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert _wait_for(lambda: PartsDir(out).exists())
    t0 = time.time()
    r = run_cli("collect", *REACH, "--episodes", "3", "--rgb", "--out", out)
    assert r.returncode == 2 and f"in use by pid {first.pid}" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert time.time() - t0 < 60  # refused at start, not after collecting
    assert first.wait(timeout=600) == 0
    assert not lock_path(out).exists()


@pytest.mark.slow
def test_ctrl_c_with_workers_keeps_the_parts_and_prints_one_message(tmp_path):
    out = tmp_path / "r.h5"
    r = ctrl_c(["datagen/collect.py", *REACH, "--episodes", "6", "--workers", "2", "--out", out],
               when=lambda pid: PartsDir(out).exists() and len(PartsDir(out).done()) >= 1)
    assert r.returncode == 130, r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr, r.stderr[-3000:]
    assert f"interrupted: finished episodes are kept in {out}.parts; run the same command again to resume" in r.stderr
    assert len(PartsDir(out).done()) >= 1 and not out.exists()


@pytest.mark.slow
def test_second_training_into_the_same_out_refuses(tmp_path, reach_dataset):
    data, _ = reach_dataset
    out = tmp_path / "run"
    args = [sys.executable, "train/run.py", "--data", str(data), "--preset", "tiny", "--steps", "400", "--batch-size", "16",
            "--rollout-episodes", "0", "--final-episodes", "0", "--out", str(out)]
    first = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_for(lambda: lock_path(out).exists())
        r = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and "in use by pid" in r.stderr and "Traceback" not in r.stderr, r.stderr
    finally:
        first.kill()
        first.wait()
    with exclusive_output(out, "a test"):  # the killed holder's lock never blocks
        pass


def test_lock_of_a_killed_process_never_blocks(tmp_path):
    out = tmp_path / "x.h5"
    code = ("import time, sys; from stamp_ms.output_lock import exclusive_output\n"
            f"with exclusive_output({str(out)!r}, 'a test'):\n    print('held', flush=True); time.sleep(600)\n")
    holder = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(StampError, match=f"in use by pid {holder.pid}"):
        with exclusive_output(out, "a test"):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert lock_path(out).exists()  # left behind by kill -9 ...
    with exclusive_output(out, "a test"):  # ... and taken at once
        pass


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(c) for c in (task / "children").read_text().split()]
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


@pytest.mark.slow
def test_killed_collection_leaves_no_orphan_workers(tmp_path):
    out = tmp_path / "orphans.h5"
    proc = subprocess.Popen([sys.executable, "datagen/collect.py", *REACH, "--episodes", "6", "--workers", "2", "--out", str(out)],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert _wait_for(lambda: PartsDir(out).exists() and len(PartsDir(out).done()) >= 1)
    kids = _children(proc.pid)
    assert len(kids) >= 2  # the two workers (and the resource tracker)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert _wait_for(lambda: not any(_alive(k) for k in kids), timeout=20), [k for k in kids if _alive(k)]


def test_stale_temp_files_of_dead_writers_are_swept(tmp_path):
    target = tmp_path / "latest.pt"
    dead = tmp_path / f".tmp-{2**22 + 12345}-latest.pt"  # above pid_max's default: no such process
    live = tmp_path / f".tmp-{os.getppid()}-latest.pt"
    other = tmp_path / f".tmp-{2**22 + 12345}-best.pt"
    for p in (dead, live, other):
        p.write_text("partial")
    assert sweep_stale_temps(target) == [dead]
    write_text_atomic(target, "whole")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name, "latest.pt"])


def test_unwritable_output_is_a_clear_error(tmp_path):
    r = run_cli("collect", *REACH, "--episodes", "1", "--out", "/proc/y.h5")
    assert r.returncode == 2 and "cannot create files in /proc" in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.slow
def test_rerun_that_only_assembles_says_so(tmp_path):
    out = tmp_path / "leftover.h5"
    cls = suite_class("metaworld")
    cfg = CollectConfig("metaworld", "reach-v3", cls.default_obs_config(), max_steps=100, env_options={})
    parts = PartsDir(out)
    parts.open(cfg.to_dict())
    with make_env("metaworld", "reach-v3") as env:  # what a run killed after its last attempt leaves
        ep = run_expert_episode(env, cfg, 0)
    assert ep.attrs["success"]
    parts.save(ep)
    r = run_cli("collect", *REACH, "--episodes", "1", "--out", out)
    assert r.returncode == 0 and "assembled" in r.stdout and "interrupted run" in r.stdout and "nothing to do" not in r.stdout, r.stdout
    assert out.exists() and not parts.exists()


def test_disk_full_while_collecting_is_a_clear_error(tmp_path, monkeypatch):
    import errno

    from datagen import collection

    def full(self, ep):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(collection.PartsDir, "save", full)  # a full disk cannot be made here without root mounts
    cfg = CollectConfig("metaworld", "reach-v3", suite_class("metaworld").default_obs_config(), max_steps=5, env_options={})
    out = tmp_path / "full.h5"
    with pytest.raises(StampError, match="the disk is full.*No new attempt had finished, so no parts folder was kept.*"
                                         "run the same command again"):
        collection.collect(cfg, out, 1)
    assert not out.exists() and not collection.PartsDir(out).exists()
