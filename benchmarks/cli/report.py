"""`dialmat report`: an ablation's table, CSV and plot again, from its results.json alone."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    rep = sub.add_parser("report", help="re-render an ablation's table and plot from results.json")
    rep.add_argument("results", help="the results folder (or its results.json)")
    rep.add_argument("--results-format", default="markdown", choices=["markdown", "csv", "json"])
    rep.add_argument(
        "--compare-to",
        default=None,
        help="comma-separated references of the paired differences, computed again (default: "
        "those results.json holds)",
    )
    rep.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks import report

    path = Path(args.results)
    path = path / "results.json" if path.is_dir() else path
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; run dialmat ablate first")
    try:
        results = json.loads(path.read_text())
        if args.compare_to:
            from benchmarks import paired
            from benchmarks.cli.common import names

            results["comparisons"] = paired.compare(results, tuple(names(args.compare_to)))
        written = report.render(results, path.parent)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not an ablation's results ({exc!r})") from None
    print_results(results, args.results_format, path.parent)
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return 0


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
