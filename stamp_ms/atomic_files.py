"""Files written under a temporary name and renamed into place, so a crash never leaves half a file.

Every artefact the project writes (datasets, collection parts, checkpoints, reports, videos) goes
through `atomic_path`: the writer fills a hidden sibling `.tmp-<pid>-<name>` (same suffix, so
format-sniffing writers such as imageio still work), which replaces `path` only if writing finished.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield the temporary path to write; on success it replaces `path`, on an error it is removed."""
    path = Path(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2))
