"""Suite registry: `@register_suite("name")` on a `PointCloudEnv` subclass, imported on first use.

Each suite's adapter module imports its simulator (MetaWorld/MuJoCo, ManiSkill/SAPIEN, gymnasium-robotics), so
the registry knows suites by name and imports an adapter only when its suite is asked for:
a MetaWorld user never loads SAPIEN, and the other way round.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable

from envs.base import ObsConfig, PointCloudEnv
from stamp_ms.errors import StampError

# suite name -> the module whose import registers it
SUITE_MODULES: dict[str, str] = {
    "adroit": "envs.adroit_env",
    "metaworld": "envs.metaworld_env",
    "maniskill": "envs.maniskill_env",
}
SUITES: tuple[str, ...] = tuple(sorted(SUITE_MODULES))
# suite name -> "module:class" of its GPU-simulated batched env (E scenes in one process); the others run in workers
GPU_BATCHED: dict[str, str] = {"maniskill": "envs.maniskill_batched:ManiSkillBatchedEnv"}
# suite name -> "module:class" of its batched replay of stored states (envs/state_replay.py); the others replay one demo
# at a time through their adapter
BATCHED_REPLAY: dict[str, str] = {"maniskill": "envs.maniskill_state_replay:ManiSkillStateReplay"}

_CLASSES: dict[str, type[PointCloudEnv]] = {}


def register_suite(name: str) -> Callable[[type[PointCloudEnv]], type[PointCloudEnv]]:
    def wrap(cls: type[PointCloudEnv]) -> type[PointCloudEnv]:
        cls.suite = name
        _CLASSES[name] = cls
        return cls

    return wrap


def suite_class(suite: str) -> type[PointCloudEnv]:
    if suite not in SUITE_MODULES:
        raise StampError(f"unknown suite {suite!r}; available suites: {', '.join(SUITES)}")
    if suite not in _CLASSES:
        importlib.import_module(SUITE_MODULES[suite])
    return _CLASSES[suite]


def _named_class(table: dict[str, str], suite: str) -> type | None:
    suite_class(suite)  # an unknown suite says so
    if suite not in table:
        return None
    module, name = table[suite].split(":")
    return getattr(importlib.import_module(module), name)


def gpu_batched_class(suite: str) -> type | None:
    """The suite's GPU-simulated batched env class (imported on first use), or None if it has none."""
    return _named_class(GPU_BATCHED, suite)


def batched_replay_class(suite: str) -> type | None:
    """The suite's batched replay of stored states (imported on first use), or None: its adapter replays them."""
    return _named_class(BATCHED_REPLAY, suite)


def make_env(suite: str, task: str, obs_config: ObsConfig | None = None, env_options: dict[str, Any] | None = None) -> PointCloudEnv:
    """The one constructor of adapters; `env_options` are the suite's own settings (e.g. ManiSkill's control mode)."""
    cls = suite_class(suite)
    task = cls.canonical_task(task)
    return cls(task, obs_config or cls.default_obs_config(task), **cls.check_env_options(env_options or {}))
