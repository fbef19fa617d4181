"""Files written under a temporary name and renamed into place, so a crash never leaves half a file.

Every artefact the project writes (datasets, collection parts, checkpoints, reports, videos) goes
through `atomic_path`: the writer fills a hidden sibling `.tmp-<pid>-<name>` (same suffix, so
format-sniffing writers such as imageio still work), which replaces `path` only if writing finished.
A process killed mid-write leaves its temporary file behind (GBs for a paper-size checkpoint); the
next write of the same path removes those of processes that no longer run.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from stamp_ms.errors import StampError


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def sweep_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary siblings (files or folders) of `path` left by killed writers (their PID is gone);
    returns them."""
    path = Path(path)
    pattern = re.compile(rf"^\.tmp-(\d+)-{re.escape(path.name)}$")
    removed = []
    if path.parent.is_dir():
        for p in path.parent.glob(f".tmp-*-{path.name}"):
            m = pattern.match(p.name)
            if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def is_disk_full(e: BaseException) -> bool:
    """ENOSPC (or a full quota), also as h5py reports it (an OSError whose errno is unset but whose message says so)."""
    return isinstance(e, OSError) and (e.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left on device" in str(e))


def write_failure(path: str | os.PathLike, e: OSError, kept: str, then: str) -> str:
    """What a user reads when writing `path` failed: why, what is still intact, what to do next."""
    full = is_disk_full(e)
    what = "the disk is full" if full else f"cannot write ({e.strerror or e})"
    fix = "Free space on that disk" if full else f"Make {Path(path).parent} writable"
    return f"{what} while writing {path}; {kept}. {fix}, then {then}."


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield the temporary path to write; on success it replaces `path`, on an error it is removed."""
    path = Path(path)
    sweep_stale_temps(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_new(path: str | os.PathLike, text: str) -> Path:
    """Write `text` to `path` whole, only where no file is: linked into place, which unlike a rename fails (with
    FileExistsError) where a file is, even one that appeared while this wrote."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_temps(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.link(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` whole, keeping the mode of a file it replaces (the renamed temporary file would otherwise
    bring the umask's: a read-only doc came back writable). A symbolic link stays one: its target is what is
    rewritten, as an editor would, not the link replaced by a copy."""
    path = Path(path)
    if path.is_symlink():
        path = path.resolve()
    try:
        mode: int | None = stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        mode = None
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
        if mode is not None:
            tmp.chmod(mode)
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """write_bytes_atomic of `text` in UTF-8, whatever the locale (docs hold Δt; read them back with encoding="utf-8")."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def replace_file(path: Path, data: bytes) -> None:
    """write_bytes_atomic for a command's output: a failure is a StampError that says the file is as it was."""
    try:
        write_bytes_atomic(path, data)
    except OSError as e:
        raise StampError(write_failure(path, e, "it was left as it was", "run this again")) from e


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2))


@contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success it becomes `path` (which must not exist), on an error it
    is removed. Folders left by killed writers are swept first."""
    path = Path(path)
    sweep_stale_temps(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():  # made by someone else while we wrote: theirs stays
            raise StampError(f"{path} appeared while it was being written; it was left untouched and our copy discarded.")
        os.rename(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
