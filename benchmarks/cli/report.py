"""`dialmat report`: an ablation's table, CSV and plot again, from its results.json alone (and
with `--with`, other ablations' arms beside its own)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmarks.cli.common import add_parser as add_command


def add_parser(sub) -> None:
    rep = add_command(
        sub,
        "report",
        "re-render an ablation's table and plot from results.json",
        """\
examples:
  dialmat report results/quick      the tables again, and results.md, the CSVs and the plot
  dialmat report results/quick --results-format json
                                    the tables as JSON on stdout
  dialmat report results/sweep-a --with results/no-mat
                                    a sweep point's arms beside one w/o MAT arm, paired
  dialmat report results/quick --compare-to baseline
                                    the paired differences against the baseline alone
""",
    )
    rep.add_argument("results", help="the results folder (or its results.json)")
    rep.add_argument(
        "--results-format",
        default="markdown",
        choices=["markdown", "csv", "json"],
        help="what to print (default markdown); every format is written",
    )
    rep.add_argument(
        "--compare-to",
        default=None,
        help="comma-separated references of the paired differences, computed again (default: "
        "those results.json holds)",
    )
    rep.add_argument(
        "--with",
        dest="others",
        action="append",
        default=[],
        metavar="DIR",
        help="add another ablation's arms (same split, seeds and episodes; other variants), "
        "e.g. one w/o MAT run once for every point of a sweep; repeatable",
    )
    rep.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks import report

    path, results = _read(Path(args.results))
    for other in args.others:  # its own errors name the folder and what differs
        results = report.merge(results, _read(Path(other))[1], other)
    try:
        if args.compare_to or args.others:
            from benchmarks import paired
            from benchmarks.cli.common import names

            refs = tuple(names(args.compare_to)) if args.compare_to else paired.REFERENCES
            results["comparisons"] = paired.compare(results, refs)
        written = report.render(results, path.parent)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not an ablation's results ({exc!r})") from None
    print_results(results, args.results_format, path.parent)
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return 0


def _read(path: Path) -> tuple[Path, dict]:
    """An ablation folder's (or file's) results.json: its path and contents."""
    path = path / "results.json" if path.is_dir() else path
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; run dialmat ablate first")
    try:
        return path, json.loads(path.read_text())
    except ValueError as exc:  # not JSON at all
        raise ValueError(f"{path} is not an ablation's results ({exc!r})") from None


def print_results(results: dict, fmt: str, out) -> None:
    """The finished table as markdown (what results.md holds), CSV or JSON."""
    from benchmarks import report

    if fmt == "json":
        summary = {k: v for k, v in results.items() if k != "runs"}
        table = {"table": report.table_rows(results), "comparisons": report.comparisons(results)}
        print(json.dumps(summary | table, indent=2))
    elif fmt == "csv":
        print((Path(out) / "results.csv").read_text(), end="")
    else:
        print(report.format_table(results))
