"""`dialmat report`: an ablation's table, CSV and plot again, from its results.json alone (and
with `--with`, other ablations' arms beside its own); a results page from them, or the results
in the compact form that docs/results/ commits."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from benchmarks.cli.common import add_parser as add_command
from benchmarks.cli.common import check_references, given_names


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
  dialmat report results/quick --compact docs/results/quick/results.json
                                    the results in columns, lossless, to commit (~0.1 MB)
  dialmat report docs/results/quick --notes docs/results/quick.notes.md --page docs/results/quick.md
                                    the results page: what ran, the headline, the tables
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
    rep.add_argument(
        "--page",
        type=Path,
        default=None,
        metavar="PAGE.md",
        help="write a results page (what was run, the headline, the tables) to PAGE.md, and not "
        "the files beside results.json",
    )
    rep.add_argument(
        "--notes",
        type=Path,
        default=None,
        metavar="NOTES.md",
        help="hand-written markdown that the page holds verbatim (with --page); keep numbers "
        "out of it, the page's come from the data",
    )
    rep.add_argument(
        "--compact",
        type=Path,
        default=None,
        metavar="FILE.json",
        help="write the results in the compact form (episodes' outcomes as columns, lossless; "
        "dialmat report reads it as it reads results.json) to FILE.json, and not the files "
        "beside results.json",
    )
    rep.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.results import estimates, report

    if args.notes and not args.page:
        raise ValueError("--notes is what a page holds: give --page too")
    if args.compact and args.others:
        raise ValueError("--compact writes one ablation: compact each, then give them to --with")
    if args.compact or args.page:  # before any work, as every output file is
        from benchmarks.infra.folders import check_file_out

        for option, out in (("--compact", args.compact), ("--page", args.page)):
            if out is not None:
                check_file_out(out, option)
    if args.notes is not None and args.notes.is_dir():
        raise ValueError(
            f"--notes {args.notes}: is a folder; give the markdown file the page holds"
        )
    path, results = _read(Path(args.results))
    sources = [(path, results)]  # each ablation as read, for the page's "what was run"
    for other in args.others:  # its own errors name the folder and what differs
        sources.append(_read(Path(other)))
        results = estimates.merge(results, sources[-1][1], other)
    refs = given_names("--compare-to", args.compare_to, "arm")
    if refs is not None:  # named: each must be an arm of these results, before any write
        check_references(refs, list(dict.fromkeys(r["variant"] for r in results["runs"])))
    try:
        if refs is not None:
            from benchmarks.stats import paired

            results = results | {"comparisons": paired.compare(results, tuple(refs))}
        elif args.others:  # the merge dropped each part's comparisons: the kind's, for all
            results = results | {"comparisons": estimates.comparisons(results)}
        if args.page or args.compact:
            written = _write(args, results, sources)
        else:
            written = report.render(results, path.parent)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not an ablation's results ({exc!r})") from None
    if not (args.page or args.compact):
        print_results(results, args.results_format, path.parent)
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return 0


def _write(args: argparse.Namespace, results: dict, sources: list) -> list[Path]:
    """--compact's file and --page's page."""
    from benchmarks.results import pages, store

    written = [store.write_compact(results, args.compact)] if args.compact else []
    if args.page:
        notes = args.notes.read_text() if args.notes else None
        written.append(pages.write_page(args.page, results, sources, page_command(args), notes))
    return written


def page_command(args: argparse.Namespace) -> str:
    """The `dialmat report` command that writes the page again, as the page shows it."""
    parts = ["dialmat", "report", args.results, *(x for o in args.others for x in ("--with", o))]
    parts += ["--compare-to", args.compare_to] if args.compare_to else []
    parts += ["--notes", str(args.notes)] if args.notes else []
    return shlex.join([*parts, "--page", str(args.page)])


def _read(path: Path) -> tuple[Path, dict]:
    """An ablation folder's (or file's) results.json: its path and contents."""
    path = path / "results.json" if path.is_dir() else path
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; run dialmat ablate first")
    from benchmarks.results import store
    from mat.shared.atomic import DamagedFileError

    try:
        return path, store.load(path)  # full or compact
    except DamagedFileError as exc:  # another file, or results damaged: the two look alike
        raise ValueError(
            f"{path} is not an ablation's results ({exc.problem}); give an ablation's folder or "
            f"its results.json, and if this is one, damaged, {store.REBUILD}"
        ) from None
    except (KeyError, TypeError) as exc:  # runs, but not of results' shape
        raise ValueError(f"{path} is not an ablation's results ({exc!r})") from None


def print_results(results: dict, fmt: str, out) -> None:
    """The finished table as markdown (what results.md holds), CSV or JSON."""
    from benchmarks.results import estimates, report

    if fmt == "json":
        summary = {k: v for k, v in results.items() if k != "runs"}
        table = {
            "table": estimates.table_rows(results),
            "comparisons": estimates.comparisons(results),
        }
        print(json.dumps(summary | table, indent=2))
    elif fmt == "csv":
        print((Path(out) / "results.csv").read_text(), end="")
    else:
        print(report.format_table(results))
