"""Which environment an episode runs in: suite, task, observation settings, the step limit and the suite's options.

One spec serves collection (datagen's CollectConfig adds the seed of its episodes) and rollouts. It is read back from
the config a dataset stores (and so every checkpoint trained on it carries), so a policy is evaluated on exactly what
it was trained on.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from envs.base import ObsConfig, PointCloudEnv
from envs.registry import make_env, suite_class
from stamp_ms.errors import StampError

S = TypeVar("S", bound="EnvSpec")


def obs_to_dict(obs: ObsConfig) -> dict[str, Any]:
    """An observation config as files store it (JSON-able). `images` only when some are asked for, so a file without
    images says what files said before that option existed."""
    d = {**asdict(obs), "crop_low": list(obs.crop_low), "crop_high": list(obs.crop_high), "images": list(obs.images)}
    if not obs.images:
        del d["images"]
    return d


@dataclass(frozen=True)
class EnvSpec:
    suite: str
    task: str
    obs: ObsConfig
    max_steps: int = 200
    env_options: dict[str, Any] = field(default_factory=dict)  # the suite's own settings (ManiSkill: control mode, ...)

    @classmethod
    def suite_default(cls: type[S], suite: str, task: str, **fields: Any) -> S:
        """The suite's defaults for `task` (its observation preset, step limit and options), with `fields` on top."""
        adapter = suite_class(suite)
        task = adapter.canonical_task(task)
        spec = cls(suite=suite, task=task, obs=adapter.default_obs_config(task), max_steps=adapter.default_max_steps(task),
                   env_options=adapter.check_env_options({}))
        return dataclasses.replace(spec, **fields)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "obs": obs_to_dict(self.obs)}

    @classmethod
    def from_dict(cls: type[S], d: dict[str, Any], **fields: Any) -> S:
        """From `to_dict`'s form. A config written before a field existed gets its default (as it was made); a missing
        required key raises KeyError, a wrong value TypeError or ValueError."""
        return cls(suite=d["suite"], task=d["task"], obs=ObsConfig(**d["obs"]), max_steps=int(d["max_steps"]),
                   env_options=dict(d.get("env_options", {})), **fields)

    @classmethod
    def from_config(cls, config: dict[str, Any], source: str = "the checkpoint") -> "EnvSpec":
        """From the collection config a dataset (and so every checkpoint trained on it) stores; refused with what to do
        when it does not say how the environment was built, or names a suite this install cannot run."""
        converted = config.get("source") or {}
        if isinstance(converted, dict) and converted.get("format") == "dp3-zarr":  # not a missing key to puzzle over
            raise StampError(f"{source}: its demos were converted from a DP3 zarr store ({converted.get('path', '?')}), which "
                             "stores no camera, crop or step limit, so no environment can make their point clouds again and "
                             "a policy trained on them cannot be rolled out; collect the task with datagen/collect.py for "
                             "rollouts")
        try:
            spec = EnvSpec.from_dict(config)
        except (KeyError, TypeError, ValueError) as e:
            raise StampError(f"{source} does not say how its environment was built ({type(e).__name__}: {e}); "
                             "was its dataset written by datagen/collect.py?") from e
        try:
            suite_class(spec.suite)
        except StampError as e:
            raise StampError(f"{source} was trained on suite {spec.suite!r}, which this install cannot run: {e}") from e
        return spec

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "EnvSpec":
        """The environment a dataset (`.h5`) was collected in, or a checkpoint (`.pt`) was trained for."""
        if Path(path).suffix == ".pt":
            from stamp_ms.checkpoint import load_checkpoint  # imports the models: only for a checkpoint

            config = (load_checkpoint(path).get("dataset") or {}).get("config") or {}
        else:
            from stamp_ms.data import read_info

            config = read_info(path).config
        return cls.from_config(config, str(path))

    def make(self) -> PointCloudEnv:
        """One environment of this spec (its suite's adapter)."""
        return make_env(self.suite, self.task, self.obs, self.env_options)
