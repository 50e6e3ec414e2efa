"""`dialmat perf`: the performance suite, measured ratios side by side in one run."""

from __future__ import annotations

import argparse
import json

from benchmarks import perf as suites  # the names only: each suite imports when it runs
from benchmarks.cli.common import add_parser as add_command

SUITES = ("all", *suites.SUITES, *suites.NAMED_ONLY)


def add_parser(sub) -> None:
    perf = add_command(
        sub,
        "perf",
        "performance suite: measured ratios, side by side in one run",
        """\
examples:
  dialmat perf                      every measurement: MAT, encoders, the cache, tasks, the policy
  dialmat perf mat                  every adversarial method's step against a clean step
  dialmat perf cache                the feature cache against ViT-L/14, DeBERTa-v3-base, ResNet-50
  dialmat perf policies             training from the cache vs re-encoding; batched evaluation
  dialmat perf robust --threads 1   accuracy under embedding-space PGD each method buys (paired)
  dialmat perf launchers --preset quick
                                    the quick ablation under the local and the Ray launcher
  dialmat perf hf                   inside the Hugging Face Trainer: NEFTune and FreeLB against
                                    their peers, every method's step over a clean one
  dialmat perf mat --json perf.json also write the figures as JSON ('-' for stdout)
  dialmat perf mat --device cuda    the same on a GPU (peak memory from the CUDA allocator)
""",
    )
    perf.add_argument(
        "suite",
        nargs="?",
        default="all",
        choices=SUITES,
        help="what to measure (default: all; launchers, which needs dialmat[ray], and hf, "
        "minutes, only when named)",
    )
    perf.add_argument(
        "--preset", default=None, help="launchers: the ablation to run under each (default tiny)"
    )
    perf.add_argument("--device", default="cpu", help="cpu (default) or cuda[:N]")
    perf.add_argument(
        "--rounds",
        type=int,
        default=None,
        help="timing rounds of the mat and hf suites (default 40)",
    )
    perf.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")
    perf.add_argument(
        "--no-memory", dest="memory", action="store_false", help="skip the peak-memory runs"
    )
    perf.add_argument(
        "--quick", action="store_true", help="small sizes, a few seconds (a smoke run)"
    )
    perf.add_argument(
        "--json", metavar="PATH", help="also write the results as JSON; '-' for stdout"
    )
    perf.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.perf import run_suites
    from mat.shared.atomic import atomic_write_json

    results, tables = run_suites(
        args.suite, args.device, args.rounds, args.threads, args.memory, args.quick, args.preset
    )
    if args.json == "-":
        print(json.dumps(results, indent=2))
        return 0
    print("\n\n".join(tables))
    if args.json:
        atomic_write_json(args.json, results)
        print(f"\nwrote {args.json}")
    return 0
