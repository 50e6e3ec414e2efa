"""The `dialmat` command line (also `python -m benchmarks`): one module per command.

Each command module has `add_parser(sub)` and `run(args)`; `main` builds the parser from them
and runs the chosen command through one error wrapper (`common.run_command`), so a user's
mistake prints one line naming the command and the thing, not a traceback.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings

from benchmarks.cli import (
    ablate,
    data,
    encoders,
    evaluate,
    perf,
    perturbations,
    policies,
    report,
    scripted,
    sweep,
    tasks,
    train,
)
from benchmarks.cli.common import EXAMPLES, run_command, version
from benchmarks.infra.console import one_line_warnings

COMMANDS = (
    perf,
    encoders,
    perturbations,
    tasks,
    data,
    scripted,
    policies,
    train,
    ablate,
    report,
    sweep,
    evaluate,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dialmat",
        description="DialMAT: moment-based adversarial training, its policy and its benchmarks.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"dialmat {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        with warnings.catch_warnings():  # restores Python's format after an in-process call
            one_line_warnings()
            return run_command(args)
    except BrokenPipeError:
        # The reader left (`dialmat perturbations | head`): stop quietly, with the status of a
        # tool that SIGPIPE ended, and point stdout at /dev/null, else Python's flush of it at
        # exit fails a second time.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
