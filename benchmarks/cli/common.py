"""What the commands share: the error wrapper, the examples, and the run options."""

from __future__ import annotations

import argparse
import errno
import sys
from collections.abc import Sequence
from importlib import metadata

EXAMPLES = """\
examples:
  dialmat perf                      every measurement: MAT, encoders, tasks, the policy
  dialmat perf policies             training from the cache vs re-encoding; batched evaluation
  dialmat perf mat                  time MAT's free and ascent modes against a clean step
  dialmat perf mat --json perf.json also write the figures as JSON ('-' for stdout)
  dialmat perf mat --device cuda    the same on a GPU (peak memory from the CUDA allocator)
  dialmat encoders 'tiny-*'         list encoders, their modality, plugin and description
  dialmat tasks                     list tasks, their presets and plugin
  dialmat data --preset quick --out data/quick
                                    generate the built-in dialgrid dataset (resumes if killed)
  dialmat data --preset quick --out data/q2 --set ambiguity=0.8 --set seed=1
                                    the same with overrides of the preset's config
  dialmat scripted data/quick       score the expert, random and scripted agents on its splits
  dialmat policies                  list the policy variants, their encoders and MAT sites
  dialmat train --variant dialmat --preset quick --seed 0 --out runs/dialmat-0
                                    train the performer (with MAT) and the Questioner
  dialmat train --variant baseline --preset quick --out runs/b0 --set train.epochs=4
                                    the same with an override of the preset's config
  dialmat train --variant dialmat --out runs/d1 --set policy.mat.txt.eps=0.5
                                    one MAT site's radius (policy.mat.eps=0.5: every site's)
  dialmat eval --run runs/dialmat-0 --split pseudo_test
                                    online evaluation, the oracle answering the Questioner
  dialmat eval --run runs/dialmat-0 --split pseudo_test --questioner never
                                    the same performer, never asking
"""


def version() -> str:
    try:
        return metadata.version("dialmat")
    except metadata.PackageNotFoundError:  # running from a checkout that is not installed
        return "unknown (not installed)"


def run_command(args: argparse.Namespace) -> int:
    """Run the parsed command; a user error exits with `dialmat COMMAND: message`."""
    try:
        return args.func(args)
    except KeyboardInterrupt:  # Ctrl-C: one line, what was kept, and the shell's 130
        print(f"dialmat {args.command}: interrupted; {_kept(args)}", file=sys.stderr)
        return 130
    except user_errors() as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        raise SystemExit(f"dialmat {args.command}: {message}") from None
    except OSError as exc:
        if exc.errno not in DISK_ERRORS:
            raise
        where = exc.filename or "a file"
        raise SystemExit(
            f"dialmat {args.command}: {where}: {exc.strerror} ({errno.errorcode[exc.errno]}); "
            f"{DISK_ERRORS[exc.errno]}"
        ) from None


def _kept(args: argparse.Namespace) -> str:
    """What an interrupted command leaves: every file is written atomically and every long
    stage checkpoints itself, so the same command resumes."""
    out = getattr(args, "out", None) or getattr(args, "run", None)
    if args.command in ("ablate", "train", "data", "eval") and out:
        return f"what finished is kept in {out}: the same command resumes"
    return "nothing was half-written"


DISK_ERRORS = {  # what a user does about a disk that refuses a write
    errno.ENOSPC: "free some space, or write elsewhere (--out, DIALMAT_HOME)",
    errno.EDQUOT: "free some of your quota, or write elsewhere (--out, DIALMAT_HOME)",
    errno.EFBIG: "a file outgrew the limit on file size (ulimit -f); raise it",
    errno.EROFS: "that filesystem is read-only; write elsewhere (--out, DIALMAT_HOME)",
    errno.EACCES: "you may not use that file; fix its permissions, or write elsewhere (--out)",
}


def user_errors() -> tuple[type[Exception], ...]:
    """A user's mistake: a name, a value, a file, a folder of another run or being written, a
    task that cannot do it, training that diverged, a failed run of an ablation. One line, no
    traceback; anything else is a bug and keeps its traceback. (Imported when an error is
    caught, so that --help stays fast.)"""
    from benchmarks.infra.lock import FolderLockedError
    from benchmarks.runner.ablate import RunFailedError
    from mat.shared.registry import UnknownNameError
    from policies.train import NonFiniteLossError

    return (
        ValueError,
        UnknownNameError,
        FileNotFoundError,
        NotImplementedError,
        RunFailedError,
        FolderLockedError,
        NonFiniteLossError,
        NotADirectoryError,
    )


def add_parser(sub, name: str, help: str, examples: str) -> argparse.ArgumentParser:
    """A subcommand: `help` is its line in `dialmat --help` and its own description, and its
    examples are the epilog of `dialmat NAME --help`."""
    return sub.add_parser(
        name,
        help=help,
        description=help[0].upper() + help[1:] + ".",
        epilog=examples,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def add_progress(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--no-progress",
        dest="progress",
        action="store_false",
        help="no progress bars or stage lines (the results are still printed)",
    )


def add_run_options(parser: argparse.ArgumentParser, out_help: str) -> None:
    """--preset, --out, --data, --task and --set, as train and ablate both take them."""
    parser.add_argument(
        "--preset",
        default="quick",
        help="a run preset: quick (default), quick-pretrained, decisive, standard, paper, tiny "
        "(benchmarks/presets.py) or a plugin's",
    )
    parser.add_argument("--out", required=True, help=out_help)
    parser.add_argument("--data", default=None, help="dataset folder (default: under DIALMAT_HOME)")
    parser.add_argument("--task", default=None, help="the preset's task unless given")
    add_overrides(
        parser,
        "KEY",
        "a run-config field at any depth: train.epochs=4, policy.mat.txt.eps=0.3, "
        "policy.mat.eps=0.3 (every MAT site), questioner.rl_batch=8",
    )


def add_overrides(parser: argparse.ArgumentParser, key: str, what: str) -> None:
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar=f"{key}=VALUE",
        help=f"override {what} (repeatable; VALUE is JSON or a bare word)",
    )


def run_overrides(args: argparse.Namespace) -> dict:
    """The run-config overrides of --set, --task and --data, as one nested mapping."""
    from policies.overrides import merge, parse_assignments

    extra: dict = {}
    if args.task is not None:
        extra["task"] = {"name": args.task}
    if args.data is not None:
        extra["data"] = str(args.data)
    return merge(parse_assignments(args.overrides), extra)


def names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def given_names(option: str, text: str | None, what: str) -> list[str] | None:
    """A comma-separated option: None when it was not given (the default applies), its names
    when it was; given but naming nothing (`--seeds ""`) is refused rather than read as not
    given, which would run the default, perhaps a whole preset's ablation."""
    if text is None:
        return None
    found = names(text)
    if not found:
        raise ValueError(
            f"{option} names no {what} (got {text!r}); name at least one, or leave {option} "
            "out for the default"
        )
    return found


def check_references(refs: Sequence[str], arms: Sequence[str]) -> None:
    """--compare-to: every reference must be an arm of the ablation (with did-you-mean), or its
    paired table would silently be left out."""
    from mat.shared.registry import unknown_name

    for ref in refs:
        if ref not in arms:
            raise ValueError(f"--compare-to: {unknown_name('arm', ref, arms)} (its arms)")


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def add_tracking(parser: argparse.ArgumentParser, store: str) -> None:
    """--track and --track-uri; `store` is where MLflow's default store goes."""
    parser.add_argument(
        "--track",
        default=None,
        choices=["mlflow", "tensorboard"],
        help=f"log each run as it trains: MLflow (default store: {store}) or TensorBoard "
        "(event files in each run folder); pip install 'dialmat[track]'",
    )
    parser.add_argument(
        "--track-uri",
        default=None,
        help="mlflow: the tracking URI, sqlite:///PATH or http(s)://HOST:PORT (an MLflow server), "
        f"checked before any work (default: sqlite:///{store})",
    )


def tracking(args: argparse.Namespace):
    """The `benchmarks.infra.tracking.Tracking` that --track and --track-uri ask for, or None;
    a URI without MLflow is refused."""
    if args.track_uri is not None and args.track != "mlflow":
        raise ValueError("--track-uri is MLflow's tracking URI; add --track mlflow")
    if args.track is None:
        return None
    from benchmarks.infra.tracking import Tracking

    return Tracking(args.track, args.track_uri)
