"""The episode runner over real worker processes: an episode whose crop empties ends as a failure, the others go on."""

import dataclasses

import numpy as np
import pytest
import torch

from envs import make_env, suite_class
from envs.env_spec import EnvSpec
from envs.worker_pool import WorkerPoolEnv
from train.rollout.evaluation import format_table
from train.rollout.runner import run_episodes

pytestmark = pytest.mark.slow  # starts worker processes: `make test-fast` leaves it out


class LiftingAgent:
    """Scripted, in place of a policy: lifts the hand at full speed in the episodes of `lift_seeds`, holds still
    in the others."""

    def __init__(self, num_envs: int, lift_seeds: set[int]) -> None:
        self.num_envs, self.lift_seeds, self.seed = num_envs, lift_seeds, [None] * num_envs
        self.plan_ms, self.plan_batch, self.observe_ms = [], [], []

    def start(self, envs, seeds) -> None:
        for e, s in zip(envs, seeds):
            self.seed[e] = s

    def act(self, obs, active) -> torch.Tensor:
        return torch.tensor([[0.0, 0.0, 1.0 if self.seed[e] in self.lift_seeds else 0.0, 0.0] for e in active])


def test_an_episode_whose_crop_empties_fails_and_the_evaluation_goes_on():
    obs = suite_class("metaworld").default_obs_config()
    probe = make_env("metaworld", "reach-v3", obs)
    hand = probe.reset(11)["agent_pos"][:3]  # reach's hand starts at the same place in every variation
    probe.close()
    around_hand = dataclasses.replace(obs, crop_low=tuple(hand - 0.06), crop_high=tuple(hand + 0.06))
    spec = EnvSpec("metaworld", "reach-v3", around_hand, max_steps=25)
    env = WorkerPoolEnv(spec, 2)
    try:
        res = run_episodes(env, LiftingAgent(2, {12}), [11, 12, 13], stop_on_success=False, progress=False)
    finally:
        env.close()
    lengths = [e.length for e in res.episodes]
    assert [e.index for e in res.episodes] == [0, 1, 2] and [e.cloud_lost for e in res.episodes] == [False, True, False]
    assert lengths[0] == lengths[2] == 25 and 5 < lengths[1] < 25, lengths  # the lifted hand leaves its box mid-episode
    lost = res.episodes[1]
    assert not lost.success and not lost.success_at_end
    summary = res.summary()
    assert summary["cloud_lost_episodes"] == 1 and summary["episodes"] == 3
    assert "ended by an empty cloud" in format_table(summary, "t")
    assert np.isfinite(summary["mean_return"])
