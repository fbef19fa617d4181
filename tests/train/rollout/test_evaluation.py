"""The evaluation's choice of batched env (worker processes or ManiSkill's GPU simulation)."""

import pytest

from envs import suite_class
from envs.env_spec import EnvSpec
from stamp_ms.errors import StampError
from train.rollout.evaluation import make_batched_env

SPEC = EnvSpec("metaworld", "reach-v3", suite_class("metaworld").default_obs_config(), max_steps=4)


def test_gpu_simulation_is_refused_for_suites_without_one():
    with pytest.raises(StampError, match="--sim gpu runs ManiSkill"):
        make_batched_env(SPEC, 2, sim="gpu")
    with pytest.raises(StampError, match="--sim must be"):
        make_batched_env(SPEC, 2, sim="cluster")
