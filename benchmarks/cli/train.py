"""`dialmat train`: one run, performer (imitation, with MAT) then Questioner (supervised + RL)."""

from __future__ import annotations

import argparse
import os

from benchmarks.cli.common import add_parser as add_command
from benchmarks.cli.common import add_run_options, run_overrides


def add_parser(sub) -> None:
    train = add_command(
        sub,
        "train",
        "train one run: performer (imitation, with MAT) then Questioner (supervised + RL)",
    )
    train.add_argument("--variant", default="dialmat", help="see dialmat policies")
    add_run_options(train, "the run folder (resumed if it exists)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--device", default="cpu", help="cpu (default) or cuda; under torchrun cuda:LOCAL_RANK"
    )
    train.add_argument(
        "--restart", action="store_true", help="start over in a folder of another run"
    )
    train.add_argument("--no-progress", dest="progress", action="store_false")
    train.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks import run as runs
    from benchmarks.config import resolve
    from policies.distributed import check_device, distributed

    config = resolve(args.preset, args.variant, args.seed, run_overrides(args))
    check_device(args.device)  # before torchrun's process group would try to use it
    with distributed(args.device) as device:
        runs.train_run(config, args.out, args.progress, device, args.restart)
    if os.environ.get("RANK", "0") == "0":  # under torchrun, one line for the run
        print(f"trained {config.variant} (seed {config.seed}) in {args.out}")
    return 0
