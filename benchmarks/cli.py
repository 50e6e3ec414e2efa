"""The `dialmat` command line (also `python -m benchmarks`)."""

from __future__ import annotations

import argparse
import json
import sys
from importlib import metadata

EXAMPLES = """\
examples:
  dialmat perf                      every measurement: MAT overhead, featurisation and cache
  dialmat perf mat                  time MAT's free and ascent modes against a clean step
  dialmat perf mat --json perf.json also write the figures as JSON ('-' for stdout)
  dialmat perf mat --device cuda    the same on a GPU (peak memory from the CUDA allocator)
  dialmat encoders 'tiny-*'         list encoders, their modality, plugin and description
"""


def version() -> str:
    try:
        return metadata.version("dialmat")
    except metadata.PackageNotFoundError:  # running from a checkout that is not installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dialmat",
        description="DialMAT: moment-based adversarial training, its policy and its benchmarks.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"dialmat {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    perf = sub.add_parser(
        "perf",
        help="performance suite: measured ratios, side by side in one run",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    perf.add_argument(
        "suite",
        nargs="?",
        default="all",
        choices=["all", "mat", "encoders"],
        help="what to measure (default: all)",
    )
    perf.add_argument("--device", default="cpu", help="cpu (default) or cuda[:N]")
    perf.add_argument(
        "--rounds",
        type=int,
        default=None,
        help="timing rounds, one step of every mode each (default 40)",
    )
    perf.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")
    perf.add_argument(
        "--no-memory", dest="memory", action="store_false", help="skip the peak-memory runs"
    )
    perf.add_argument(
        "--quick", action="store_true", help="a tiny model, a few seconds (a smoke run)"
    )
    perf.add_argument(
        "--json", metavar="PATH", help="also write the results as JSON; '-' for stdout"
    )
    perf.set_defaults(func=_perf)

    enc = sub.add_parser("encoders", help="list the registered encoders (builds none)")
    enc.add_argument("pattern", nargs="?", default=None, help="fnmatch filter, e.g. 'tiny-*'")
    enc.set_defaults(func=_encoders)
    return parser


def _encoders(args: argparse.Namespace) -> int:
    import encoders

    rows = encoders.encoder_infos(args.pattern)
    width = max([len(info.name) for info in rows] + [4])
    print(f"{'name':<{width}}  {'modality':<8}  {'plugin':<18}  description")
    for info in rows:
        plugin = info.plugin + (f" ({info.distribution})" if info.distribution else "")
        print(f"{info.name:<{width}}  {info.modality:<8}  {plugin:<18}  {info.description}")
    for error in encoders.plugin_errors():
        print(f"warning: {error}", file=sys.stderr)
    return 0


def _perf(args: argparse.Namespace) -> int:
    from benchmarks import perf_mat
    from encoders.atomic import atomic_write_json

    for flag in ("rounds", "threads"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise SystemExit(f"dialmat perf: --{flag} must be >= 1, got {value}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    results, tables = {}, []
    if args.suite in ("all", "mat"):
        cfg = perf_mat.config_from_args(
            args.quick, args.device, args.rounds, args.memory, args.threads
        )
        results["mat"] = perf_mat.run(cfg)
        tables.append(perf_mat.format_table(results["mat"]))
    if args.suite in ("all", "encoders"):
        from benchmarks import perf_encoders

        kwargs = {"items": 64, "repeats": 1} if args.quick else {}
        results["encoders"] = perf_encoders.run(**kwargs)
        tables.append(perf_encoders.format_table(results["encoders"]))
    if args.json == "-":
        print(json.dumps(results, indent=2))
    else:
        print("\n\n".join(tables))
        if args.json:
            atomic_write_json(args.json, results)
            print(f"\nwrote {args.json}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
