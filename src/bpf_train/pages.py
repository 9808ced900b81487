"""Generated blocks in Markdown pages: a script writes its tables into a docs page between marker comments, so
that the page cannot drift from the results it shows."""

from __future__ import annotations

import re
from pathlib import Path

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:-]*")


def markers(name: str) -> tuple[str, str]:
    """The begin and end comments of block ``name`` (letters, digits and ``_ . : -``)."""
    if not _NAME.fullmatch(name):
        raise ValueError(
            f"block name {name!r}: use letters, digits and _ . : - (starting with a letter or digit)"
        )
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def write_block(page: Path, name: str, markdown: str) -> Path:
    """Put ``markdown`` between block ``name``'s markers in ``page``, replacing what was there; a block the page
    does not have yet is appended at its end (the page is created if missing). Text outside the block is kept
    byte for byte. Raises ValueError, naming the page, if a marker is missing or appears twice."""
    page = Path(page)
    begin, end = markers(name)
    text = page.read_text() if page.is_file() else ""
    counts = (text.count(begin), text.count(end))
    block = f"{begin}\n{markdown.strip()}\n{end}"
    if counts == (0, 0):
        text = f"{text.rstrip()}\n\n{block}\n" if text.strip() else f"{block}\n"
    elif counts == (1, 1) and text.index(begin) < text.index(end):
        start, stop = text.index(begin), text.index(end) + len(end)
        text = text[:start] + block + text[stop:]
    else:
        raise ValueError(
            f"{page}: block {name!r} needs one {begin} followed by one {end}; found {counts[0]} and {counts[1]}"
        )
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text(text)
    return page
