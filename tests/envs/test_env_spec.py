"""One spec of an environment for collection and rollouts: a collection's config is the spec plus a seed, in the flat
form every dataset stores, and reading it back gives the spec a rollout of its checkpoints uses."""

import dataclasses

import pytest

from datagen.collection import CollectConfig, migrated
from envs import suite_class
from envs.env_spec import EnvSpec
from stamp_ms.errors import StampError


def test_a_collection_config_is_the_env_spec_plus_a_seed():
    cfg = CollectConfig.suite_default("metaworld", "reach", seed=3)
    adapter = suite_class("metaworld")
    assert (cfg.task, cfg.obs, cfg.max_steps, cfg.seed) == ("reach-v3", adapter.default_obs_config("reach-v3"),
                                                             adapter.default_max_steps("reach-v3"), 3)
    stored = cfg.to_dict()
    assert set(stored) == {"suite", "task", "obs", "max_steps", "env_options", "seed"}  # the file's flat form
    assert stored["obs"]["crop_low"] == list(cfg.obs.crop_low)  # JSON-able
    assert list(stored) == ["suite", "task", "obs", "max_steps", "seed", "env_options"]  # as files have always had it
    assert "images" not in stored["obs"]  # a file without images says what files said before --images existed
    with_images = dataclasses.replace(cfg, obs=dataclasses.replace(cfg.obs, images=("corner", "topview")))
    assert with_images.to_dict()["obs"]["images"] == ["corner", "topview"]
    assert CollectConfig.from_dict(with_images.to_dict()) == with_images
    assert CollectConfig.from_dict(stored) == cfg
    spec = EnvSpec.from_config(stored, "a dataset")  # what a rollout of a checkpoint trained on it reads
    assert spec == EnvSpec(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(EnvSpec)})
    assert dataclasses.replace(cfg, max_steps=7).to_dict() == {**stored, "max_steps": 7}


def test_an_older_config_is_read_with_the_defaults_it_was_made_with():
    stored = CollectConfig.suite_default("metaworld", "reach-v3").to_dict()
    del stored["env_options"]  # written before the suites took options
    assert CollectConfig.from_dict(stored).env_options == {}
    assert migrated(stored) == {**stored, "env_options": {}}


def test_a_config_that_does_not_say_how_the_env_was_built_is_refused():
    with pytest.raises(StampError, match="does not say how its environment was built .KeyError: 'max_steps'"):
        EnvSpec.from_config({"suite": "metaworld", "task": "reach-v3", "obs": CollectConfig.suite_default("metaworld", "reach-v3").to_dict()["obs"]},
                              "x.pt")
    with pytest.raises(KeyError):  # a collection's own reader: its callers name the file
        CollectConfig.from_dict({k: v for k, v in CollectConfig.suite_default("metaworld", "reach-v3").to_dict().items()
                                 if k != "seed"})
