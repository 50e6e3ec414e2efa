"""`dialmat train`: one run, performer (imitation, with MAT) then Questioner (supervised + RL)."""

from __future__ import annotations

import argparse
import contextlib
import os
from pathlib import Path

from benchmarks.cli.common import add_parser as add_command
from benchmarks.cli.common import add_progress, add_run_options, add_tracking, run_overrides
from benchmarks.cli.common import tracking as tracking_of


def add_parser(sub) -> None:
    train = add_command(
        sub,
        "train",
        "train one run: performer (imitation, with MAT) then Questioner (supervised + RL)",
        """\
examples:
  dialmat train --variant dialmat --preset quick --seed 0 --out runs/dialmat-0
                                    the performer (with MAT), then the Questioner
  dialmat train --variant baseline --out runs/b0 --set train.epochs=4
                                    with an override of the preset's config
  dialmat train --variant dialmat --out runs/d1 --set policy.mat.txt.eps=0.5
                                    one MAT site's radius (policy.mat.eps: every site's)
  dialmat train --variant dialmat --out runs/d1 --set train.lr=3e-4 --restart
                                    start over in a folder of another run
  dialmat train --variant dialmat --out runs/d1 --track mlflow
                                    each epoch logged to MLflow (runs/d1/mlflow.db)
  torchrun --nproc_per_node 2 -m benchmarks train --variant dialmat --out runs/ddp
                                    data-parallel over two processes (same numbers as one)
""",
    )
    train.add_argument("--variant", default="dialmat", help="see dialmat policies")
    add_run_options(train, "the run folder (resumed if it exists)")
    train.add_argument("--seed", type=int, default=0, help="the run's seed (default 0)")
    train.add_argument(
        "--device", default="cpu", help="cpu (default) or cuda; under torchrun cuda:LOCAL_RANK"
    )
    train.add_argument(
        "--restart", action="store_true", help="start over in a folder of another run"
    )
    add_tracking(train, "OUT/mlflow.db")
    add_progress(train)
    train.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    track = tracking_of(args)
    if track:  # its library, and a given store answering and taking a write: before any work
        track.check()
    from benchmarks.config import resolve
    from benchmarks.kinds.embodied.train import train_run
    from policies.distributed import check_device, distributed

    config = resolve(args.preset, args.variant, args.seed, run_overrides(args))
    check_device(args.device)  # before torchrun's process group would try to use it
    out = Path(args.out)
    done = (out / "questioner.pt").is_file() and not args.restart
    lead = os.environ.get("RANK", "0") == "0"  # under torchrun: one line, one tracked run
    tracker = _tracker(track, config, out) if lead else None
    with tracker or contextlib.nullcontext():  # its MLflow run ends as this block does
        with distributed(args.device) as device:
            on_epoch = tracker.epochs if tracker else None
            train_run(config, out, args.progress, device, args.restart, on_epoch=on_epoch)
        if tracker:
            from benchmarks.infra.tracking import catch_up

            catch_up(tracker, out)
    if lead:
        print(_summary(config, out, done))
    return 0


def _tracker(track, config, out: Path):
    """The run's tracker (--track), or None; it opens once the run has claimed `out`."""
    if track is None:
        return None
    from benchmarks.infra.tracking import open_tracker

    return open_tracker(track.under(out), out, config)


def _summary(config, out: Path, done_before: bool) -> str:
    """Where the run saved what it trained, and its best epoch by pseudo_valid loss."""
    from mat.shared.atomic import read_json

    fix = f"the same command with --restart trains the run again (or remove {out})"
    state = read_json(out / "performer" / "history.json", fix)
    best, epochs = state["best"], len(state["history"])
    what = "already trained" if done_before else "trained"
    return (
        f"{what}: {config.variant} (seed {config.seed}), best epoch {best['epoch']} of {epochs} "
        f"(pseudo_valid loss {best['val_loss']:.4f}); saved {out / 'performer' / 'best.pt'} "
        f"and {out / 'questioner.pt'}"
    )
