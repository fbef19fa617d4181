"""Where a model or a simulation runs: `cpu` or `cuda[:K]`, one form for every command and library call."""

from __future__ import annotations

import re

from stamp_ms.errors import StampError

DEVICE_FORM = re.compile(r"cpu|cuda(:[0-9]+)?")


def device_kind(device: str) -> str:
    """cpu or cuda, from `cpu` or `cuda[:K]`; anything else is refused. For a device that comes from elsewhere than a
    command line (a replay's caller, a recloud's settings): --device checks the same form while parsing
    (stamp_ms.cli.Device)."""
    if not DEVICE_FORM.fullmatch(device):
        raise StampError(f"device {device!r} is not cpu or cuda[:K]")
    return device.partition(":")[0]
