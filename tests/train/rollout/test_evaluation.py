"""The evaluation's choice of batched env (worker processes or ManiSkill's GPU simulation)."""

import pytest

from envs import suite_class
from envs.env_spec import EnvSpec
from stamp_ms.errors import StampError
from train.rollout.evaluation import make_batched_env

SPEC = EnvSpec("metaworld", "reach-v3", suite_class("metaworld").default_obs_config(), max_steps=4)


def test_gpu_simulation_is_refused_for_suites_without_one():
    with pytest.raises(StampError, match="GPU simulation, which only maniskill has; suite 'metaworld' runs in worker"):
        make_batched_env(SPEC, 2, sim="gpu")
    with pytest.raises(StampError, match="--sim must be"):
        make_batched_env(SPEC, 2, sim="cluster")


def test_the_registry_names_the_gpu_batched_env_of_a_suite():
    """The suite rule lives in envs/registry.py: evaluation names no suite. Only ManiSkill has one (imported lazily)."""
    from envs.registry import gpu_batched_class

    assert gpu_batched_class("metaworld") is None and gpu_batched_class("adroit") is None
    assert gpu_batched_class("maniskill").__name__ == "ManiSkillBatchedEnv"
    with pytest.raises(StampError, match="unknown suite 'isaac'"):
        gpu_batched_class("isaac")
