"""`dialmat scripted`: score dialgrid's expert, random and scripted agents on a dataset."""

from __future__ import annotations

import argparse

from benchmarks.cli.common import add_parser as add_command


def add_parser(sub) -> None:
    scripted = add_command(
        sub,
        "scripted",
        "score dialgrid's scripted agents on a dataset",
        """\
examples:
  dialmat scripted data/quick       the expert, random and scripted agents on every split
  dialmat scripted data/quick --splits pseudo_test --episodes 500 --json scripted.json
""",
    )
    scripted.add_argument("root", help="a dialgrid dataset folder")
    scripted.add_argument(
        "--splits",
        default="train,valid_seen,valid_unseen,pseudo_valid,pseudo_test",
        help="comma-separated (default: all five)",
    )
    scripted.add_argument("--episodes", type=int, default=200, help="per split (default 200)")
    scripted.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    scripted.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.tasks.dialgrid import check
    from mat.shared.atomic import atomic_write_json

    results = check.run(args.root, args.splits.split(","), args.episodes)
    print(check.format_table(results))
    if args.json:
        atomic_write_json(args.json, results)
    return 0
