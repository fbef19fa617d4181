"""The folder of finished parts beside an output file (`OUT.parts/`, `OUT.recloud-parts/`).

A long write (a collection, a recloud) keeps each finished piece as its own file here, so a killed run loses only
the piece in progress and the same command resumes. settings.json records what the pieces were made with: a
resume with other settings is refused, because its pieces would not belong in one file.
"""

from __future__ import annotations

import json
import os
import re
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

from stamp_ms.atomic_files import is_disk_full, write_text_atomic
from stamp_ms.config_diff import config_differences
from stamp_ms.errors import DatasetError, StampError

SETTINGS = "settings.json"
PART_NAME = re.compile(r"^(attempt_\d{6}\.(h5|failed)|demo_\d{6}\.h5)$")  # a collection's attempts, a recloud's demos


class PartsFolder:
    """`root/`: settings.json and the parts; `what` names the run in messages ("collection", "recloud")."""

    def __init__(self, root: Path, what: str) -> None:
        self.root = root
        self.what = what

    def exists(self) -> bool:
        """Whether a run's folder is here: settings.json or a finished part. A folder that remove() kept for a user's
        files is none, so the same command then says "nothing to do" instead of redoing its work."""
        return (self.root / SETTINGS).is_file() or bool(self.parts())

    def open(self, settings: dict[str, Any], migrate: Callable[[dict[str, Any]], dict[str, Any]] = lambda d: d) -> None:
        """Create the folder or take up the one there; `migrate` brings the stored settings to today's form first."""
        self.root.mkdir(parents=True, exist_ok=True)
        for stale in self.root.glob(".tmp-*"):  # leftovers of a killed write
            stale.unlink()
        meta = self.root / SETTINGS
        if meta.exists() and self.parts():
            diffs = config_differences(migrate(json.loads(meta.read_text())), settings)
            if diffs:
                raise DatasetError(
                    f"{self.root} holds a resumable {self.what} made with other settings:\n  " + "\n  ".join(diffs)
                    + f"\nRun the original command to finish it, choose another --out, or delete {self.root}."
                )
        else:  # new, or nothing finished yet: nothing to protect
            write_text_atomic(meta, json.dumps(settings, indent=2))

    def path(self, name: str) -> Path:
        return self.root / name

    def parts(self, pattern: str = "*") -> list[Path]:
        """The finished parts whose names match `pattern`: files named as a run names its parts (PART_NAME), so
        settings.json, half-written files and anything a user put in the folder are none."""
        return sorted(p for p in self.root.glob(pattern) if PART_NAME.match(p.name) and p.is_file() and not p.is_symlink())

    def remove(self) -> None:
        """Delete what a run put here (settings.json, its parts, half-written files), then the folder if that leaves it
        empty. Anything else is a user's (a training run started inside it, notes): it is kept, with the folder, and
        a note on stderr says so, instead of going with the parts."""
        ours = [self.root / SETTINGS, *self.root.glob(".tmp-*"), *self.parts()]
        for p in ours:
            if p.is_file() or p.is_symlink():
                p.unlink()
        others = sorted(p.name + ("/" if p.is_dir() else "") for p in self.root.iterdir())
        if not others:
            self.root.rmdir()
            return
        # a line of its own: the run's progress bar is still open on stderr here, its line not yet ended
        print(f"\nnote: the {self.what}'s own files were removed from {self.root}, but the folder was kept: it also holds "
              f"{', '.join(others[:5])}{' ...' if len(others) > 5 else ''}, which the {self.what} did not write. Move them "
              f"elsewhere and delete the folder.", file=sys.stderr)

    def remove_if_unused(self) -> None:
        """Remove the folder if it holds no finished part (only settings.json, or a killed write's leftovers): a run
        refused before its first part (a camera the model lacks, an empty crop) then leaves nothing behind, while a
        folder with finished parts stays for the resume. Only the holder of the output's lock may call this, so
        that no other run is filling the folder."""
        if self.exists() and not self.parts():
            self.remove()

    @contextmanager
    def failures_explained(self, out: str | os.PathLike, pieces: str) -> Iterator[None]:
        """Around a whole run that writes `out` through this folder (its lock held): on any failure the folder goes if
        it holds no finished part (remove_if_unused); a full disk becomes an error that says what was kept of the
        finished `pieces` ("attempts", "demos") and that `out` is untouched."""
        try:
            yield
        except Exception as e:
            self.remove_if_unused()
            if not (isinstance(e, OSError) and is_disk_full(e)):
                raise
            if self.exists():
                kept, then = f"Finished {pieces} are kept in {self.root}", "run the same command again to resume"
            else:
                kept, then = f"No new {pieces[:-1]} had finished, so no parts folder was kept", "run the same command again"
            raise StampError(f"the disk is full ({e}). {kept} and {out} is untouched; free space and {then}.") from e
