"""Worker processes that die with their parent, so a `kill -9` of a run leaves no orphan behind.

A pool worker blocked on its task queue never notices that its parent is gone: after `kill -9` of
`collect.py --workers 2` both workers (1.4 GB each) kept running. On Linux the kernel can send a
signal to a process when its parent dies (`prctl(PR_SET_PDEATHSIG)`); call this first in a worker.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """SIGKILL this process when its parent exits (Linux); exit now if the parent is already gone."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the parent died before the call above took effect
        os._exit(1)
