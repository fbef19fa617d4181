"""One writer per output: an OS lock held for a whole collection or training run.

Two runs into the same `--out` would interleave their files silently (a collection's config saying
`rgb: true` over demos without colours; two trainings' `metrics.jsonl` mixed). `fcntl.flock` on a
lock file beside the output makes the second run refuse at once, naming the holder; the kernel
drops the lock when its process dies, so a stale lock of a killed run never blocks.
"""

from __future__ import annotations

import fcntl
import os
import socket
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from stamp_ms.errors import StampError


def lock_path(out: str | os.PathLike) -> Path:
    """`OUT.lock` beside the output (a dataset file or a training directory), so that taking it creates neither."""
    out = Path(out)
    return out.with_name(out.name + ".lock")


@contextmanager
def exclusive_output(out: str | os.PathLike, what: str) -> Iterator[Path]:
    """Hold the lock of `out` for the body; another holder makes this raise a StampError naming it."""
    path = lock_path(out)
    while True:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise StampError(f"cannot create files in {path.parent} ({e.strerror}); choose a writable --out") from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise StampError(f"{out} is in use by {holder} ({what} in progress; lock {path}). Wait for it to finish, "
                             "or choose another --out.") from None
        try:  # the holder before us may have removed the file after we opened it: lock the one on disk
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on host {socket.gethostname()}".encode(), 0)
    try:
        yield path
    finally:
        try:
            path.unlink()
        except FileNotFoundError:
            pass
        os.close(fd)
