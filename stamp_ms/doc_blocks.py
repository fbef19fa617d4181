"""Generated blocks in hand-written docs: the text between a start and an end marker, replaced by a script's output."""

from __future__ import annotations

from pathlib import Path

from stamp_ms.errors import StampError


def fill_block(doc: str, start: str, end: str, body: str) -> str | None:
    """`doc` with the text between `start` and the first `end` after it replaced by `body`; None without a start marker
    followed by an end marker (missing or swapped markers: the caller names them)."""
    before, found, rest = doc.partition(start)
    if not found or end not in rest:
        return None
    return f"{before}{start}\n{body}\n{end}{rest.split(end, 1)[1]}"


def filled_doc(path: Path, markers: tuple[str, str], text: str) -> bytes:
    """The doc at `path` (UTF-8) with `text` between its markers, as bytes to write: a script checks this before it
    writes any output (or, for a long run, before it starts), and a doc it cannot fill is a StampError."""
    try:
        doc = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise StampError(f"{path} is not UTF-8 text ({e.reason} at byte {e.start}): give the markdown doc to fill") from None
    except OSError as e:
        raise StampError(f"{path} cannot be read ({e.strerror or e})") from None
    filled = fill_block(doc, *markers, text)
    if filled is None:
        raise StampError(f"{path} lacks the markers {markers[0]} ... {markers[1]} (the start marker, then the end one): "
                         "add them where the generated text goes")
    return filled.encode("utf-8")
