"""How a file was made: the command line, the time and the versions of the packages that shaped its contents.
Every file stamp-ms writes (a collection, a conversion, a recloud, an export) carries them."""

from __future__ import annotations

import shlex
import sys
import time
from importlib import metadata

PACKAGES = ("stamp-ms", "numpy", "torch", "open3d", "h5py", "gymnasium", "mujoco", "metaworld", "gymnasium-robotics", "mani-skill", "sapien")


def provenance(command: str = "") -> dict[str, str]:
    """How and when a file was made: the command line (this process's by default) and the time."""
    return {"command": command or shlex.join([sys.executable, *sys.argv]), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def package_versions() -> dict[str, str]:
    """The installed versions of PACKAGES (those not installed are left out)."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out
