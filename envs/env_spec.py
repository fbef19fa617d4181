"""Which environment a policy runs in: suite, task, observation settings, the suite's options and the step limit.

Read from the collection config a dataset stores (and so every checkpoint trained on it carries), so a policy is
evaluated on exactly what it was trained on.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from envs.base import ObsConfig
from envs.registry import suite_class
from stamp_ms.errors import StampError


@dataclass(frozen=True)
class RolloutSpec:
    suite: str
    task: str
    obs: ObsConfig
    max_steps: int
    env_options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_collect_config(cls, config: dict[str, Any], source: str = "the checkpoint") -> "RolloutSpec":
        """From the collection config a dataset (and so every checkpoint trained on it) stores."""
        try:
            spec = cls(suite=config["suite"], task=config["task"], obs=ObsConfig(**config["obs"]), max_steps=int(config["max_steps"]),
                       env_options=dict(config.get("env_options", {})))
        except (KeyError, TypeError, ValueError) as e:
            raise StampError(f"{source} does not say how its environment was built ({type(e).__name__}: {e}); "
                             "was its dataset written by datagen/collect.py?") from e
        try:
            suite_class(spec.suite)
        except StampError as e:
            raise StampError(f"{source} was trained on suite {spec.suite!r}, which this install cannot run: {e}") from e
        return spec

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "RolloutSpec":
        """The environment a dataset (`.h5`) was collected in, or a checkpoint (`.pt`) was trained for."""
        if Path(path).suffix == ".pt":
            from stamp_ms.checkpoint import load_checkpoint  # imports the models: only for a checkpoint

            config = (load_checkpoint(path).get("dataset") or {}).get("config") or {}
        else:
            from stamp_ms.data import read_info

            config = read_info(path).config
        return cls.from_collect_config(config, str(path))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
