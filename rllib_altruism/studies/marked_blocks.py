"""Marked blocks of a text file (the README): figures a report command writes, between two
comment markers, so that every figure there comes from a committed results file."""

from __future__ import annotations

from pathlib import Path


class MarkedBlockError(ValueError):
    """The file lacks the markers of the block asked for (or they are out of order)."""


def check_marked_block(path: Path, begin: str, end: str) -> str:
    """The text of ``path`` if it holds the markers ``begin`` and then ``end``; else
    `MarkedBlockError` naming the file (also when it cannot be read)."""
    try:
        text = Path(path).read_text()
    except OSError as error:
        raise MarkedBlockError(f"{path}: cannot be read ({error.strerror})") from None
    if begin not in text or end not in text.split(begin, 1)[1]:
        raise MarkedBlockError(f"{path}: lacks the markers {begin!r} ... {end!r}, in that order")
    return text


def rewrite_marked_block(path: Path, begin: str, end: str, body: str) -> None:
    """Replace what lies between the markers ``begin`` and ``end`` of ``path`` by ``body``;
    the rest of the file is kept byte for byte."""
    text = check_marked_block(path, begin, end)
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    Path(path).write_text(f"{head}{begin}\n{body.strip()}\n{end}{tail}")
