"""Generated blocks in hand-written docs: the text between a start and an end marker, replaced by a script's output."""

from __future__ import annotations


def fill_block(doc: str, start: str, end: str, body: str) -> str | None:
    """`doc` with the text between `start` and the first `end` after it replaced by `body`; None without a start marker
    followed by an end marker (missing or swapped markers: the caller names them)."""
    before, found, rest = doc.partition(start)
    if not found or end not in rest:
        return None
    return f"{before}{start}\n{body}\n{end}{rest.split(end, 1)[1]}"
