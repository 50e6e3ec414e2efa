"""`dialmat perturbations`: the registered perturbation methods (builds none)."""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch

from benchmarks.cli.common import add_parser as add_command


def add_parser(sub) -> None:
    cmd = add_command(
        sub,
        "perturbations",
        "list the registered perturbation methods (MAT, FreeLB, SMART, ..., plugins')",
        """\
examples:
  dialmat perturbations             every method: name, schedule, source, description
  dialmat perturbations freelb -v   with its options and their defaults
""",
    )
    cmd.add_argument("pattern", nargs="?", default=None, help="fnmatch filter, e.g. 'f*'")
    cmd.add_argument("-v", "--verbose", action="store_true", help="also each method's options")
    cmd.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from encoders.perturbations import get_method, list_perturbations

    names = [n for n in list_perturbations() if fnmatch.fnmatchcase(n, args.pattern or "*")]
    methods = [get_method(n) for n in names]
    width = max([len(n) for n in names] + [4])
    print(f"{'name':<{width}}  {'schedule':<8}  {'source':<14}  description")
    for m in methods:
        print(f"{m.name:<{width}}  {m.schedule:<8}  {m.source:<14}  {m.description}")
        config = getattr(m.factory, "config_class", None)
        if args.verbose and config is not None:
            for field in dataclasses.fields(config):
                print(f"{'':<{width}}    {field.name} = {field.default!r}")
            try:  # what budget=eps sets, with eps = 1 (a plugin may take no budget)
                mapped = m.factory.budget_options(1.0, {})
            except (AttributeError, TypeError, ValueError):
                continue
            shown = ", ".join(
                f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v!r}"
                for k, v in mapped.items()
            )
            print(f"{'':<{width}}    budget=1 sets: {shown}")
    return 0  # a plugin skipped was a warning when it was read, once
