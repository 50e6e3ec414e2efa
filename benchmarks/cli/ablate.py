"""`dialmat ablate`: the main job, every variant x seed trained and evaluated (Table 1)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from benchmarks.cli.common import add_parser as add_command
from benchmarks.cli.common import (
    add_progress,
    add_run_options,
    add_tracking,
    check_references,
    given_names,
    run_overrides,
    tracking,
)
from benchmarks.cli.report import print_results

EXAMPLES = """\
examples:
  dialmat ablate --preset quick --out results/quick
                      the paper's five Table 1 variants x 3 seeds on the built-in task
  dialmat ablate --preset quick --out results/q9 --variants all
                      every registered variant (built-ins: MAT on text or image alone, controls)
  dialmat ablate --preset quick --out results/q --variants dialmat,dialmat-no-mat --seeds 0,1
                      a subset
  dialmat ablate --preset quick --out results/q4 --set train.epochs=4 --jobs 2
                      an override of every run, two runs at a time (default: one per core)
  dialmat ablate --preset quick --out results/eps --split pseudo_valid --set policy.mat.eps=1.0
                      every MAT site's radius (policy.mat.img.eps=1.0: one site's), tuned on
                      pseudo_valid, never on pseudo_test
  dialmat ablate --preset decisive --out /shared/decisive --launcher ray --address auto
                      every run a task on a running Ray cluster (pip install 'dialmat[ray]')
  dialmat ablate --preset paper --out results/p --launcher ray --gpus-per-run 1 --device cuda
                      on a Ray cluster of this machine's GPUs, each run on a GPU of its own
  dialmat report results/quick      re-render the table, CSV and plot from results.json
"""


def add_parser(sub) -> None:
    ab = add_command(
        sub,
        "ablate",
        "the main job: every variant x seed trained and evaluated, the paper's Table 1",
        EXAMPLES,
    )
    add_run_options(ab, "the results folder (resumed if it exists)")
    ab.add_argument(
        "--variants",
        default=None,
        help="comma-separated, or 'all' (default: the preset's; quick: the paper's five Table 1 "
        "rows)",
    )
    ab.add_argument("--seeds", default=None, help="comma-separated (default: 0..N-1 of the preset)")
    ab.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs in parallel processes, one thread each (default: the machine's cores)",
    )
    ab.add_argument(
        "--compare-to",
        default=None,
        help="comma-separated references of the paired differences (default: the preset's, "
        "else dialmat-no-mat,baseline; those the ablation runs)",
    )
    ab.add_argument(
        "--device", default="cpu", help="cpu (default) or cuda: where the runs train and evaluate"
    )
    ab.add_argument(
        "--split",
        default="",
        help="where every run is evaluated (default: the preset kind's, pseudo_test for "
        "dialgrid and heldout_test for text; choose on pseudo_valid or heldout_valid)",
    )
    ab.add_argument(
        "--questioner", default="learned", help="learned (default), never, all or appearance"
    )
    ab.add_argument(
        "--restart", action="store_true", help="start over in a folder of another config"
    )
    ab.add_argument(
        "--results-format",
        default="markdown",
        choices=["markdown", "csv", "json"],
        help="what to print when done (all are written)",
    )
    ab.add_argument(
        "--keep-going",
        action="store_true",
        help="when a run fails, let the others finish (default: stop them); the failed are named",
    )
    add_tracking(ab, "OUT/mlflow.db")
    launch = ab.add_argument_group("where the runs run")
    launch.add_argument(
        "--launcher",
        default="local",
        choices=["local", "ray"],
        help="local: processes on this machine (default); ray: tasks on a Ray cluster",
    )
    launch.add_argument(
        "--address",
        default=None,
        help="ray: the running cluster ('auto', or HOST:PORT; default: start one on this machine "
        "for the command)",
    )
    launch.add_argument(
        "--cpus-per-run",
        type=float,
        default=None,
        help="ray: CPUs each run asks for, and its torch threads (default 1; without --address, "
        "at most this machine's cores)",
    )
    launch.add_argument(
        "--gpus-per-run",
        type=float,
        default=None,
        help="ray: GPUs each run asks for (default 0; with --device cuda, at least 1)",
    )
    launch.add_argument(
        "--max-retries",
        type=int,
        default=None,
        help="ray: reruns of a run whose worker or node died (default 2; a run whose code "
        "raised is never rerun)",
    )
    add_progress(ab)
    ab.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.config import preset_info
    from benchmarks.runner import ablate

    if args.jobs is not None and args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    seeds = given_names("--seeds", args.seeds, "seed") or ()
    try:
        seeds = tuple(int(s) for s in seeds)
    except ValueError:
        raise ValueError(f"--seeds wants comma-separated integers, got {args.seeds!r}") from None
    compare_to = given_names("--compare-to", args.compare_to, "arm")
    config = ablate.AblationConfig(
        args.preset,
        _variants(args.variants),
        seeds,
        run_overrides(args),
        args.split,
        args.questioner,
    )
    jobs = args.jobs or os.cpu_count() or 1
    own = preset_info(args.preset).references  # the preset's, e.g. decisive's random control
    if compare_to is not None:  # named: each must be an arm, before any work
        check_references(compare_to, config.variants)
    default = own or config.kind.references
    references = tuple(compare_to) if compare_to is not None else default
    results = ablate.ablate(
        config,
        args.out,
        jobs,
        args.restart,
        args.progress,
        references,
        args.device,
        _launcher(args, jobs),
        tracking(args),
    )
    print_results(results, args.results_format, args.out)
    if args.progress:  # after the table: where everything is
        out = Path(args.out)
        files = ("results.json", "results.md", "results.csv", "comparisons.csv")
        files += ("results.png", "robust.png")
        written = ", ".join(str(out / f) for f in files if (out / f).exists())
        print(f"wrote {written}; each run's own files under {out / 'runs'}", file=sys.stderr)
    return 0


def _variants(arg: str | None) -> tuple[str, ...]:
    """--variants: () for the preset's, every registered one (in registration order) for all."""
    from policies.variants import VARIANTS

    if arg == "all":
        return tuple(entry.name for entry in VARIANTS.entries())
    return tuple(given_names("--variants", arg, "variant") or ())


RAY_ONLY = ("address", "cpus_per_run", "gpus_per_run", "max_retries")


def _launcher(args: argparse.Namespace, jobs: int):
    """The launcher the flags ask for; a Ray flag without `--launcher ray` is refused."""
    given = {name: getattr(args, name) for name in RAY_ONLY if getattr(args, name) is not None}
    if args.launcher == "local":
        if given:
            flags = ", ".join(f"--{name.replace('_', '-')}" for name in given)
            raise ValueError(f"{flags}: the Ray launcher's; add --launcher ray")
        from benchmarks.runner.launchers.local import LocalLauncher

        return LocalLauncher(jobs, args.keep_going)
    from benchmarks.runner.launchers.ray import RayLauncher

    return RayLauncher(keep_going=args.keep_going, jobs=args.jobs, **given)  # its defaults
