"""What a long command tells the person watching it, on stderr (stdout keeps the results, so
that `--results-format json > results.json` holds JSON alone): a header per stage with its
time, and a line per finished run.

>>> duration(75.4), duration(3725)
('1:15', '1:02:05')
"""

from __future__ import annotations

import contextlib
import sys
import time
import warnings
from collections.abc import Iterator


def say(text: str, show: bool = True) -> None:
    """One line on stderr (above any progress bar)."""
    if show:
        from tqdm import tqdm

        tqdm.write(text, file=sys.stderr)


@contextlib.contextmanager
def stage(name: str, detail: str, show: bool = True) -> Iterator[None]:
    """`== name: detail` when the stage starts, `   name: done in M:SS` when it ends."""
    say(f"== {name}: {detail}", show)
    start = time.perf_counter()
    yield
    say(f"   {name}: done in {duration(time.perf_counter() - start)}", show)


def duration(seconds: float) -> str:
    """M:SS, or H:MM:SS from an hour."""
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def run_line(variant: str, seed: int, numbers: str, seconds: float) -> str:
    """A finished run: its arm, its seed, its headline numbers (its kind's `run_line`), and
    how long it took.

    >>> run_line("dialmat", 1, "SR 0.310  PWSR 0.262", 75.0)
    '   dialmat seed 1: SR 0.310  PWSR 0.262  (1:15)'
    """
    return f"   {variant} seed {seed}: {numbers}  ({duration(seconds)})"


def one_line_warnings() -> None:
    """Warnings as the CLI's other messages are, one plain line (`warning: ...`) on stderr, not
    Python's `file:line: UserWarning` with the source line after it. For the command's own
    process and its workers; a library caller keeps Python's format.

    >>> import io
    >>> python_s = warnings.showwarning
    >>> one_line_warnings()
    >>> with contextlib.redirect_stderr(io.StringIO()) as err:
    ...     warnings.warn("plugin 'x' skipped")
    >>> err.getvalue().splitlines()
    ["warning: plugin 'x' skipped"]
    >>> warnings.showwarning = python_s
    """

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"warning: {message}", file=file or sys.stderr)

    warnings.showwarning = show
