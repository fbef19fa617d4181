"""A policy trained on ManiSkill demos is evaluated in ManiSkill worker processes, in the env's own action units."""

import json
import subprocess
import sys

import numpy as np
import pytest

from stamp_ms.checkpoint import policy_from_checkpoint
from tests.conftest import REPO
from tests.train.conftest import tiny_checkpoint
from train.rollout.evaluation import RolloutEvaluator, rollout_spec

pytestmark = pytest.mark.slow  # trains or runs rollouts: `make test-fast` leaves it out


@pytest.fixture(scope="module")
def maniskill_checkpoint(maniskill_dataset, tmp_path_factory):
    data, _ = maniskill_dataset
    return tiny_checkpoint(data, tmp_path_factory.mktemp("maniskill_ckpt"))


def test_eval_runs_maniskill_in_workers_with_joint_targets(maniskill_checkpoint, maniskill_dataset, tmp_path):
    r = subprocess.run([sys.executable, "train/eval.py", "--ckpt", str(maniskill_checkpoint), "--episodes", "2", "--num-envs", "2",
                        "--max-steps", "8", "--json", str(tmp_path / "eval.json"),
                        "--video", str(tmp_path / "videos"), "--quiet"],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "eval.json").read_text())
    assert rep["suite"] == "maniskill" and rep["task"] == "PickCube-v1" and rep["episodes"] == 2
    assert all(e["length"] == 8 for e in rep["per_episode"])  # ManiSkill episodes run to their limit
    assert rep["episode_end"] == "step limit" and rep["complete"] is True
    assert 0 <= rep["success_once"] <= 1 and 0 <= rep["success_at_end"] <= rep["success_once"] and "mean_return" in rep
    assert len(list((tmp_path / "videos").glob("*.mp4"))) == 1


def test_actions_are_joint_targets_not_clipped_to_unit_range(maniskill_checkpoint):
    policy, ck = policy_from_checkpoint(maniskill_checkpoint)
    with RolloutEvaluator(rollout_spec(ck, max_steps=4), num_envs=1) as ev:
        res = ev.run(policy, 1, keep_actions=True, progress=False, stop_on_success=False)
    acts = np.stack(res.episodes[0].actions)
    # PickCube's demos hold joint 4 near -2 rad (its range is [-3.07, -0.07]); a [-1, 1] clip would pin it at -1
    assert acts.shape == (4, 8) and acts[:, 3].min() < -1.2, acts[:, 3]


def test_one_seed_gives_the_same_maniskill_episodes_for_one_and_two_workers(maniskill_checkpoint):
    policy, ck = policy_from_checkpoint(maniskill_checkpoint)
    runs = {}
    for n in (1, 2):
        with RolloutEvaluator(rollout_spec(ck, max_steps=3), num_envs=n) as ev:
            runs[n] = ev.run(policy, 2, seed=1, keep_actions=True, progress=False)
    assert [e.index for e in runs[1].episodes] == [e.index for e in runs[2].episodes] == [0, 1]  # none lost
    for a, b in zip(runs[1].episodes, runs[2].episodes, strict=True):
        assert (a.seed, a.length, a.success) == (b.seed, b.length, b.success) and a.length == 3
        assert np.abs(np.stack(a.actions) - np.stack(b.actions)).max() < 1e-4
        assert abs(a.episode_return - b.episode_return) < 1e-4


def test_the_default_maniskill_episode_length_follows_the_demos():
    from envs.env_spec import EnvSpec
    from envs.registry import suite_class
    from train.rollout.evaluation import default_max_steps

    spec = EnvSpec("maniskill", "PickCube-v1", suite_class("maniskill").default_obs_config(), max_steps=400)
    dataset = {"env_args": {"max_episode_steps": 50}, "num_demos": 10, "total_steps": 700}
    assert default_max_steps(dataset, spec) == 110  # 1.5 x 70 = 105, rounded up to 110 (above the registered 50)
    assert default_max_steps({**dataset, "total_steps": 200}, spec) == 50  # short demos: the registered limit
    assert default_max_steps({"env_args": {"max_episode_steps": 50}}, spec) == 50
    # issue #25: a file written before collection stored the registered limit (None) gets it from ManiSkill's registry,
    # not the collection's budget of 400
    assert default_max_steps({**dataset, "env_args": {"max_episode_steps": None}}, spec) == 110
    assert default_max_steps({"env_args": {}, "num_demos": 2, "total_steps": 40}, spec) == 50


def test_a_collected_maniskill_file_stores_the_registered_limit(maniskill_dataset):
    """Issue #25: the dataset's env_args carry the task's registered max_episode_steps (PickCube-v1: 50)."""
    from stamp_ms.data import read_info

    assert read_info(maniskill_dataset[0]).env_args["max_episode_steps"] == 50


def test_the_wrapper_made_from_a_checkpoint_observes_as_its_dataset(maniskill_checkpoint, maniskill_dataset):
    from envs.env_spec import EnvSpec
    from envs.maniskill_wrapper import PointCloudWrapper

    spec = EnvSpec.from_file(maniskill_dataset[0])
    assert EnvSpec.from_file(maniskill_checkpoint) == spec
    env = PointCloudWrapper.from_dataset(maniskill_checkpoint)
    try:
        obs, _ = env.reset(seed=3)
        assert obs["point_cloud"].shape == (1, spec.obs.num_points, 3)
        assert (tuple(env.box.low), tuple(env.box.high)) == (tuple(spec.obs.crop_low), tuple(spec.obs.crop_high))
        assert env.unwrapped.control_mode == spec.env_options.get("control_mode", "pd_joint_pos")
    finally:
        env.close()
