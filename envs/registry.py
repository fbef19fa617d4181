"""Suite registry: `@register_suite("name")` on a `PointCloudEnv` subclass."""

from __future__ import annotations

from typing import Callable

from envs.base import ObsConfig, PointCloudEnv
from stamp_ms.errors import StampError

SUITES: dict[str, type[PointCloudEnv]] = {}


def register_suite(name: str) -> Callable[[type[PointCloudEnv]], type[PointCloudEnv]]:
    def wrap(cls: type[PointCloudEnv]) -> type[PointCloudEnv]:
        cls.suite = name
        SUITES[name] = cls
        return cls

    return wrap


def suite_class(suite: str) -> type[PointCloudEnv]:
    if suite not in SUITES:
        raise StampError(f"unknown suite {suite!r}; available suites: {', '.join(sorted(SUITES))}")
    return SUITES[suite]


def make_env(suite: str, task: str, obs_config: ObsConfig | None = None) -> PointCloudEnv:
    cls = suite_class(suite)
    return cls(cls.canonical_task(task), obs_config or cls.default_obs_config())
