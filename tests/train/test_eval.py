"""train/eval.py and the rollout evaluator on real MetaWorld: report schema, seeds vs --num-envs, errors."""

import gc
import json
import os
import signal
import subprocess
import sys
import time

import h5py
import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from envs.worker_pool import WorkerPoolEnv
from stamp_ms.checkpoint import load_checkpoint, policy_from_checkpoint
from stamp_ms.models import make_config
from stamp_ms.rollout import PolicyAgent
from tests.conftest import REPO, ctrl_c, worker_processes
from train.rollout.evaluation import RolloutEvaluator, eval_seeds, rollout_spec
from train.rollout.runner import EvaluationAborted, run_episodes
from train.trainer import TrainConfig, Trainer

pytestmark = pytest.mark.slow  # trains or runs rollouts: `make test-fast` leaves it out


def run_eval(*args):
    return subprocess.run([sys.executable, "train/eval.py", *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def checkpoint(small_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_ckpt")
    tcfg = TrainConfig(data=str(small_dataset), out=str(out), steps=20, batch_size=32, lr=1e-3, warmup_steps=5, eval_every=0)
    Trainer(tcfg, make_config("stamp", "tiny")).train(progress=False)
    return out / "latest.pt"


def test_eval_cli_reports_and_records(checkpoint, tmp_path):
    r = run_eval("--ckpt", checkpoint, "--episodes", 3, "--num-envs", 2, "--max-steps", 25, "--seed", 4,
                 "--json", tmp_path / "eval.json", "--video", tmp_path / "videos", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "success rate" in r.stdout and "mean episode length" in r.stdout
    rep = json.loads((tmp_path / "eval.json").read_text())
    assert {"success_rate", "success_once", "success_at_end", "mean_return", "episodes", "mean_episode_length", "latency_ms"} <= set(rep)
    assert rep["complete"] is True and rep["worker_restarts"] == 0 and rep["episode_end"] == "first success or step limit"
    assert 0.0 <= rep["success_rate"] <= 1.0 and rep["episodes"] == 3 and len(rep["per_episode"]) == 3
    assert rep["suite"] == "metaworld" and rep["task"] == "reach-v3" and rep["seed"] == 4
    assert [e["seed"] for e in rep["per_episode"]] == eval_seeds(4, 3)
    for e in rep["per_episode"]:
        assert 1 <= e["length"] <= 25 and (e["success"] == (e["success_step"] is not None))
        assert e["success"] or e["length"] == 25  # ends at success, else runs to the last step
    assert rep["success_rate"] == np.mean([e["success"] for e in rep["per_episode"]])
    assert rep["mean_episode_length"] == np.mean([e["length"] for e in rep["per_episode"]])
    lat = rep["latency_ms"]
    assert lat["calls"] > 0 and 0 < lat["median"] <= lat["p90"] and 1 <= lat["mean_batch"] <= 2
    (video,) = rep["videos"]
    assert [f for f in imageio.get_reader(video)][0].shape == (256, 512, 3)
    frames = sum(1 for _ in imageio.get_reader(video))
    assert frames == rep["per_episode"][0]["length"] + 1  # the first observation, then one per step


def test_one_seed_gives_the_same_episodes_for_one_and_two_envs(checkpoint):
    policy, ck = policy_from_checkpoint(checkpoint)
    spec = rollout_spec(ck, max_steps=20)
    runs = {}
    for n in (1, 2):
        with RolloutEvaluator(spec, n) as ev:
            runs[n] = ev.run(policy, 3, seed=0, stop_on_success=False, keep_actions=True, progress=False)
    a, b = runs[1].episodes, runs[2].episodes
    assert [(e.seed, e.success, e.length, e.success_step) for e in a] == [(e.seed, e.success, e.length, e.success_step) for e in b]
    assert all(e.length == 20 for e in a)
    for x, y in zip(a, b, strict=True):
        # the policy's batch differs (1 vs 2 rows), which changes matmul rounding only
        assert np.abs(np.stack(x.actions) - np.stack(y.actions)).max() < 1e-4
        assert abs(x.episode_return - y.episode_return) < 1e-3 * max(1.0, abs(x.episode_return))
    assert len({e.seed for e in a}) == 3  # three different variations


def test_streaming_and_full_window_rollouts_agree(checkpoint):
    policy, ck = policy_from_checkpoint(checkpoint)
    with RolloutEvaluator(rollout_spec(ck, max_steps=15), 1) as ev:
        s = ev.run(policy, 1, seed=1, stop_on_success=False, keep_actions=True, progress=False)
        f = ev.run(policy, 1, seed=1, stop_on_success=False, keep_actions=True, streaming=False, progress=False)
    assert np.abs(np.stack(s.episodes[0].actions) - np.stack(f.episodes[0].actions)).max() < 1e-4


def test_corrupt_or_foreign_checkpoints_are_refused_clearly(checkpoint, tmp_path):
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(checkpoint.read_bytes()[:5000])
    r = run_eval("--ckpt", bad, "--episodes", 1)
    assert r.returncode == 2 and "not a readable checkpoint" in r.stderr and "Traceback" not in r.stderr
    ck = load_checkpoint(checkpoint)
    ck["dataset"]["config"]["suite"] = "isaac"
    torch.save(ck, tmp_path / "isaac.pt")
    r = run_eval("--ckpt", tmp_path / "isaac.pt", "--episodes", 1)
    assert r.returncode == 2 and "suite 'isaac'" in r.stderr and "available suites: adroit, maniskill, metaworld" in r.stderr
    r = run_eval("--ckpt", tmp_path / "missing.pt")
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = run_eval("--ckpt", checkpoint, "--num-envs", 0)
    assert r.returncode == 2 and "--num-envs" in r.stderr
    if not torch.cuda.is_available():
        r = run_eval("--ckpt", checkpoint, "--device", "cuda")
        assert r.returncode == 2 and "argument --device: cuda: this machine has no CUDA device" in r.stderr, r.stderr


def run_eval_in(folder, *args):
    """train/eval.py from `folder`, which then shows what the command wrote (MuJoCo writes MUJOCO_LOG.TXT there)."""
    return subprocess.run([sys.executable, os.path.join(REPO, "train/eval.py"), *map(str, args)], cwd=folder,
                          env={**os.environ, "PYTHONPATH": REPO}, capture_output=True, text=True, timeout=600)


def test_a_diverged_checkpoint_is_refused_before_any_episode(checkpoint, tmp_path):
    """EMA weights all NaN (a diverged training) were evaluated as a policy: success 0/1, NaN controls in MuJoCo."""
    ck = load_checkpoint(checkpoint)
    ck["ema"]["model"] = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in ck["ema"]["model"].items()}
    torch.save(ck, tmp_path / "diverged.pt")
    r = run_eval_in(tmp_path, "--ckpt", "diverged.pt", "--episodes", 1, "--num-envs", 1, "--max-steps", 5, "--json", "eval.json")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "diverged.pt: its EMA weights hold NaN or inf" in r.stderr and "Use another checkpoint" in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["diverged.pt"]  # no report, no MUJOCO_LOG.TXT


def test_files_that_are_no_checkpoint_or_a_newer_one_are_named_as_such(checkpoint, tmp_path):
    text, half = tmp_path / "notes.pt", tmp_path / "half.pt"
    text.write_text("c" * 40 + "\n")  # 'c' is pickle's GLOBAL opcode: the weights-only unpickler said "could run code"
    with h5py.File(tmp_path / "data.h5", "w") as f:
        f.create_dataset("actions", data=np.zeros((2000, 4)))
    half.write_bytes((tmp_path / "data.h5").read_bytes()[:8000])
    for path in (text, half):
        r = run_eval("--ckpt", path, "--episodes", 1)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert f"{path} is not a PyTorch checkpoint file (corrupt, or another kind of file)" in r.stderr, r.stderr
        assert "could run code" not in r.stderr
    ck = load_checkpoint(checkpoint)
    torch.save({**ck, "format": 99}, tmp_path / "future.pt")
    r = run_eval("--ckpt", tmp_path / "future.pt", "--episodes", 1)
    assert r.returncode == 2 and "written in checkpoint format 99, newer than this code's format 3: update stamp-ms" in r.stderr, r.stderr


def test_a_bad_device_is_refused_before_anything_is_written(checkpoint, tmp_path):
    r = run_eval_in(tmp_path, "--ckpt", checkpoint, "--episodes", 1, "--json", "eval.json", "--video", "videos", "--device", "banana")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "argument --device: expected cpu or cuda[:K]" in r.stderr and "'banana'" in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []


def test_json_never_replaces_the_checkpoint_or_another_file(checkpoint, tmp_path):
    """Probe 5: --json naming the checkpoint it read replaced it with the report (exit 0). Only an earlier report of
    eval.py is replaced; anything else is refused before the evaluation."""
    ckpt = tmp_path / "copy.pt"
    ckpt.write_bytes(checkpoint.read_bytes())
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": 1}')
    for target, says in ((ckpt, "is the checkpoint --ckpt reads"), (notes, "is not a report of train/eval.py")):
        before = target.read_bytes()
        r = run_eval("--ckpt", ckpt, "--episodes", 1, "--max-steps", 5, "--json", target, "--quiet")
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert target.read_bytes() == before and "success rate" not in r.stdout
    report = tmp_path / "eval.json"
    for _ in range(2):  # an earlier report is replaced
        r = run_eval("--ckpt", ckpt, "--episodes", 1, "--num-envs", 1, "--max-steps", 5, "--json", report, "--quiet")
        assert r.returncode == 0 and json.loads(report.read_text())["complete"] is True, r.stderr


def test_a_video_folder_is_made_before_the_evaluation_and_a_failed_video_keeps_the_numbers(checkpoint, tmp_path):
    r = run_eval("--ckpt", checkpoint, "--episodes", 1, "--max-steps", 5, "--video", "/proc/videos", "--quiet")
    assert r.returncode == 2 and "--video /proc/videos cannot be made" in r.stderr and "success rate" not in r.stdout, r.stderr
    videos = tmp_path / "videos"
    for outcome in ("success", "failure"):  # a folder where the video goes: its write fails after the episodes
        (videos / f"reach-v3_episode000_{outcome}.mp4").mkdir(parents=True)
    r = run_eval("--ckpt", checkpoint, "--episodes", 1, "--num-envs", 1, "--max-steps", 5, "--video", videos,
                 "--json", tmp_path / "eval.json", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "0 of 1 videos were written" in r.stderr, r.stderr
    assert "success rate" in r.stdout and json.loads((tmp_path / "eval.json").read_text())["complete"] is True
    assert f"the results are in the table above and {tmp_path / 'eval.json'}" in r.stderr


def test_ctrl_c_while_the_workers_start_prints_one_message(checkpoint):
    """Ctrl-C while the workers import (seconds on 2 cores): they ignore it from birth, the parent reports it. (The
    parent ignores it too while it hands a worker its start-up data: the press comes once the parent hears it again.)"""

    def workers_importing(pid: int) -> bool:
        with open(f"/proc/{pid}/status") as f:
            ignored = int(f.read().split("SigIgn:")[1].split()[0], 16)
        return len(worker_processes(pid)) == 2 and not ignored & (1 << (signal.SIGINT - 1))

    r = ctrl_c(["train/eval.py", "--ckpt", checkpoint, "--episodes", 20, "--num-envs", 2], when=workers_importing)
    assert r.returncode == 130 and r.stderr.rstrip().endswith("interrupted"), r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr, r.stderr[-3000:]


class KillingPool(WorkerPoolEnv):
    """Real worker processes; `kill -9` of worker 1 right before the steps listed in `kill_at` (counted over the run)."""

    def __init__(self, spec, num_envs, kill_at):
        super().__init__(spec, num_envs)
        self.kill_at, self.calls = set(kill_at), 0

    def step(self, actions):
        self.calls += 1
        if self.calls in self.kill_at or (self.kill_at == {"always"} and self.calls > 4):
            os.kill(self.worker_pids()[-1], signal.SIGKILL)
            time.sleep(0.3)
        return super().step(actions)


def test_a_worker_killed_mid_evaluation_is_restarted_and_its_episode_rerun(checkpoint, capfd):
    policy, ck = policy_from_checkpoint(checkpoint)
    spec = rollout_spec(ck, max_steps=6)
    seeds = eval_seeds(0, 3)
    runs = {}
    for name, kill_at in (("clean", ()), ("killed", (3, 9))):
        env = KillingPool(spec, 2, kill_at)
        try:
            agent = PolicyAgent(policy, 2, action_low=env.action_low, action_high=env.action_high, max_steps=6)
            runs[name] = run_episodes(env, agent, seeds, stop_on_success=False, keep_actions=True, progress=False)
        finally:
            env.close()
    clean, killed = runs["clean"], runs["killed"]
    gc.collect()  # a pool discarded untidily would print from its __del__
    assert "Traceback" not in capfd.readouterr().err  # the workers' too: they write to the same descriptor
    assert killed.restarts == 2 and clean.restarts == 0 and killed.summary()["worker_restarts"] == 2
    assert [e.index for e in killed.episodes] == [0, 1, 2] and all(e.length == 6 for e in killed.episodes)
    assert max(e.attempts for e in killed.episodes) >= 2
    for a, b in zip(clean.episodes, killed.episodes, strict=True):  # a rerun episode is the same episode
        assert (a.seed, a.success, a.length) == (b.seed, b.success, b.length)
        assert np.abs(np.stack(a.actions) - np.stack(b.actions)).max() < 1e-5


def test_a_worker_that_keeps_dying_stops_the_evaluation_keeping_finished_episodes(checkpoint):
    policy, ck = policy_from_checkpoint(checkpoint)
    spec = rollout_spec(ck, max_steps=4)
    env = KillingPool(spec, 1, {"always"})  # episode 0 runs steps 1-4, then every step kills the worker
    try:
        agent = PolicyAgent(policy, 1, action_low=env.action_low, action_high=env.action_high, max_steps=4)
        with pytest.raises(EvaluationAborted, match=r"episode 1 \(seed \d+\) was interrupted 2 times.*after 1 of 3") as err:
            run_episodes(env, agent, eval_seeds(0, 3), stop_on_success=False, progress=False, max_restarts=1)
    finally:
        env.close()
    partial = err.value.partial
    assert [e.index for e in partial.episodes] == [0] and partial.episodes[0].length == 4
    assert partial.summary()["episodes"] == 1


def test_odd_paths_and_a_deleted_dataset(small_dataset, tmp_path):
    """Issue #26: spaces and non-ASCII characters in every path (inspect, convert, train, eval), and an evaluation
    after the training file is gone: the checkpoint says how to build the environment, the file is not needed."""
    from tests.conftest import run_cli

    data = tmp_path / "dir with spaces" / "ünïcødé 数据.h5"
    data.parent.mkdir()
    data.write_bytes(small_dataset.read_bytes())
    r = run_cli("inspect_dataset", data, "--render", tmp_path / "dir with spaces" / "wolke ☁.png")
    assert r.returncode == 0 and "ünïcødé 数据.h5" in r.stdout and (tmp_path / "dir with spaces" / "wolke ☁.png").exists(), r.stderr
    r = run_cli("convert", "--to", "lerobot", data, "--out", tmp_path / "lé robot 输出")
    assert r.returncode == 0 and (tmp_path / "lé robot 输出" / "meta" / "info.json").exists(), r.stderr
    run = tmp_path / "rün dir" / "训练 1"
    Trainer(TrainConfig(data=str(data), out=str(run), steps=2, batch_size=16, eval_every=0), make_config("stamp", "tiny")).train(progress=False)
    data.unlink()
    report = run / "évál 报告.json"
    r = run_eval("--ckpt", run / "latest.pt", "--episodes", 1, "--num-envs", 1, "--max-steps", 5, "--json", report)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert json.loads(report.read_text(encoding="utf-8"))["episodes"] == 1
