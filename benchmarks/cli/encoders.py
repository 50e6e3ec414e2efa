"""`dialmat encoders`: the registered encoders (builds none)."""

from __future__ import annotations

import argparse

from benchmarks.cli.common import add_parser as add_command


def add_parser(sub) -> None:
    enc = add_command(
        sub,
        "encoders",
        "list the registered encoders (builds none)",
        """\
examples:
  dialmat encoders                  every encoder: name, modality, plugin, description
  dialmat encoders 'tiny-*'         those whose name matches
""",
    )
    enc.add_argument("pattern", nargs="?", default=None, help="fnmatch filter, e.g. 'tiny-*'")
    enc.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import encoders

    rows = encoders.encoder_infos(args.pattern)
    width = max([len(info.name) for info in rows] + [4])
    print(f"{'name':<{width}}  {'modality':<8}  {'plugin':<18}  description")
    for info in rows:
        plugin = info.plugin + (f" ({info.distribution})" if info.distribution else "")
        print(f"{info.name:<{width}}  {info.modality:<8}  {plugin:<18}  {info.description}")
    return 0  # a plugin skipped was a warning when it was read, once
