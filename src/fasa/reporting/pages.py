"""The generated blocks of hand-written Markdown pages: the text between a report's marker lines.

`fasa report --readme/--doc` replaces only what lies between ``<!-- fasa report: begin -->`` and
``<!-- fasa report: end -->`` (or a named block's markers); the rest of the page is the author's.
"""

from __future__ import annotations

import os
from pathlib import Path

from fasa.errors import UsageError

BEGIN, END = "<!-- fasa report: begin -->", "<!-- fasa report: end -->"


def markers(block: str | None = None) -> tuple[str, str]:
    """The begin and end lines of the report block ``block`` (None: the main one, BEGIN and END)."""
    if block is None:
        return BEGIN, END
    return f"<!-- fasa report {block}: begin -->", f"<!-- fasa report {block}: end -->"


def write_block(document: Path, body: str, out: Path, heading: str = "#### ", block: str | None = None) -> None:
    """Replace the text between the report markers of ``document``; image links follow the move.

    The report's ``## `` headings become ``heading``, so the block nests under the document's own.
    """
    text = check_block(document, block)
    begin, end = markers(block)
    prefix = Path(os.path.relpath(out, document.parent)).as_posix()
    for name in sorted({p.name for p in out.glob("*.png")}):
        body = body.replace(f"]({name})", f"]({prefix}/{name})")
    body = body.replace("## ", heading)
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    tmp = document.with_name(document.name + ".tmp")
    tmp.write_text(f"{head}{begin}\n{body.strip()}\n{end}{tail}")
    os.replace(tmp, document)  # a kill mid-write never leaves the README half-written


def check_block(document: Path, block: str | None = None) -> str:
    """The text of ``document``, which must hold the report markers (checked before any run is read)."""
    begin, end = markers(block)
    if not document.is_file():
        raise UsageError(f"{document}: file not found (it needs a '{begin}' ... '{end}' block to fill)")
    text = document.read_text()
    if begin not in text or end not in text:
        raise UsageError(f"{document} has no '{begin}' ... '{end}' block to fill")
    return text
