"""train/eval.py and the rollout evaluator on real MetaWorld: report schema, seeds vs --num-envs, errors."""

import json
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from stamp_ms.models import make_config
from tests.conftest import REPO
from train.evaluation import RolloutEvaluator, eval_seeds, rollout_spec
from train.trainer import TrainConfig, Trainer, load_checkpoint, policy_from_checkpoint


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
    assert {"success_rate", "episodes", "mean_episode_length", "latency_ms"} <= set(rep)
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
    for x, y in zip(a, b):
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
    ck["dataset"]["config"]["suite"] = "adroit"
    torch.save(ck, tmp_path / "adroit.pt")
    r = run_eval("--ckpt", tmp_path / "adroit.pt", "--episodes", 1)
    assert r.returncode == 2 and "suite 'adroit'" in r.stderr and "available suites: maniskill, metaworld" in r.stderr
    r = run_eval("--ckpt", tmp_path / "missing.pt")
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = run_eval("--ckpt", checkpoint, "--num-envs", 0)
    assert r.returncode == 2 and "--num-envs" in r.stderr
    if not torch.cuda.is_available():
        r = run_eval("--ckpt", checkpoint, "--device", "cuda")
        assert r.returncode == 2 and "no CUDA device is visible" in r.stderr
