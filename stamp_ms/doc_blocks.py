"""Generated blocks in hand-written docs: the text between a start and an end marker, replaced by a script's output."""

from __future__ import annotations


def fill_block(doc: str, start: str, end: str, body: str) -> str | None:
    """`doc` with the text between `start` and `end` (the first of each) replaced by `body`; None without both markers."""
    if start not in doc or end not in doc:
        return None
    before, rest = doc.split(start, 1)
    return f"{before}{start}\n{body}\n{end}{rest.split(end, 1)[1]}"
