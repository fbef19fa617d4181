"""A device's form, for callers outside the command line (its --device form is tests/stamp_ms/test_cli.py's)."""

import pytest

from stamp_ms.devices import device_kind
from stamp_ms.errors import StampError


def test_device_kind_is_cpu_or_cuda_with_an_optional_index():
    assert [device_kind(d) for d in ("cpu", "cuda", "cuda:1")] == ["cpu", "cuda", "cuda"]
    for bad in ("gpu", "cuda:x", "cpu:0", ""):
        with pytest.raises(StampError, match="is not cpu or cuda"):
            device_kind(bad)
