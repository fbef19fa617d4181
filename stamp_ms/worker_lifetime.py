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
import threading
from contextlib import contextmanager
from typing import Iterator

_PR_SET_PDEATHSIG = 1
# Looked up at import, in the parent: a child forked from a threaded process (a Ray worker, whose
# `subprocess` preexec_fn calls die_with_parent) must not dlopen between fork and exec.
_LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None


def die_with_parent(parent_pid: int) -> None:
    """SIGKILL this process when its parent exits (Linux); exit now if the parent is already gone."""
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the parent died before the call above took effect
        os._exit(1)



@contextmanager
def children_ignore_interrupts() -> Iterator[None]:
    """Processes started inside ignore Ctrl-C for good; keep the block to the starting of processes, because this
    process ignores it too while the block lasts.

    A terminal's Ctrl-C goes to the whole process group: each worker would print its own KeyboardInterrupt traceback
    (even while still importing) over the parent's one-line message. An ignored signal stays ignored across fork and
    exec, and Python then leaves it so; the parent reports Ctrl-C and stops its workers. (A blocked signal mask would
    not do: multiprocessing's spawn clears it.) Only the main thread can change the handler; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def stop_worker_processes() -> None:
    """Terminate this process's multiprocessing children now (on Ctrl-C: rather than after their current tasks)."""
    import multiprocessing

    for child in multiprocessing.active_children():
        child.terminate()
