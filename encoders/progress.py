"""Progress that reads well where it is shown: a tqdm bar on a terminal, and plain lines (one
every `INTERVAL` seconds, and the last) where stderr is a file or a pipe, so that a CI log or
`make demo > log 2>&1` holds lines, not one long row of carriage returns.

>>> bar = progress_bar(range(3), desc="demo", disable=True)
>>> sum(bar)
3
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any, TextIO

from tqdm import tqdm

INTERVAL = 15.0  # seconds between two plain lines


def progress_bar(
    iterable: Iterable | None = None,
    *,
    desc: str,
    total: float | None = None,
    unit: str = "it",
    disable: bool = False,
    **options: Any,
) -> tqdm:
    """A tqdm bar over `iterable` (or of `total` steps, advanced with `update`), written to
    stderr: redrawn in place on a terminal, else as a plain line every INTERVAL seconds."""
    stream = sys.stderr
    if stream.isatty() or disable:
        return tqdm(
            iterable, desc=desc, total=total, unit=unit, disable=disable, dynamic_ncols=True,
            **options,
        )  # fmt: skip
    return tqdm(
        iterable, desc=desc, total=total, unit=unit, file=_Lines(stream), mininterval=INTERVAL,
        maxinterval=INTERVAL, ascii=True, **options,
    )  # fmt: skip


class _Lines:
    """A stream for tqdm that turns each redraw into a line of its own."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "").rstrip("\n")
        if text.strip():
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()
