"""Simulator adapters with one point-cloud observation interface.

Each suite is one `PointCloudEnv` subclass registered with `@register_suite`;
`make_env` is the only constructor the rest of the project calls. Adapters (and so
their simulators) are imported on first use of their suite, never by `import envs`.
"""

import os

# MuJoCo picks its GL backend at import time: headless EGL unless the user chose one.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from envs.base import ObsConfig, PointCloudEnv
from envs.registry import SUITES, make_env, register_suite, suite_class

__all__ = ["ObsConfig", "PointCloudEnv", "SUITES", "make_env", "register_suite", "suite_class"]
