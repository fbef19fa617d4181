"""Which code made an artefact: the git commit of this checkout, so that a study's report says what it ran."""

from __future__ import annotations

import subprocess
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@lru_cache(maxsize=1)
def source_commit() -> str:
    """The checkout's HEAD, with "+changes" when tracked files differ from it; "unknown" outside a git checkout
    (an installed wheel, or no git)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10)
        if head.returncode:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                               text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.stdout.strip()[:12] + ("+changes" if dirty else "")


def stage_commits(out: Path) -> list[str]:
    """The commits a study's finished stages ran at (done/<stage>.json), most used first."""
    import json

    counts: dict[str, int] = {}
    for rec in sorted((out / "done").glob("*.json")):
        try:
            data = json.loads(rec.read_text())
        except (OSError, ValueError):
            continue
        commit = data.get("commit", "not recorded") if isinstance(data, dict) else "not recorded"  # a damaged record
        counts[commit] = counts.get(commit, 0) + 1
    return [f"{c} ({n} stage{'s' * (n > 1)})" for c, n in sorted(counts.items(), key=lambda kv: -kv[1])]
