"""`dialmat data`: generate a task's dataset (traj_data.json + frames), in parallel, resumable."""

from __future__ import annotations

import argparse
from pathlib import Path

from benchmarks.cli.common import add_overrides, add_progress
from benchmarks.cli.common import add_parser as add_command


def add_parser(sub) -> None:
    data = add_command(
        sub,
        "data",
        "generate a task's dataset (traj_data.json + frames), in parallel, resumable",
        """\
examples:
  dialmat data --preset quick --out data/quick
                                    the built-in dialgrid dataset (resumes if killed)
  dialmat data --preset quick --out data/q2 --set ambiguity=0.8 --set seed=1
                                    with overrides of the preset's config
  dialmat data --preset quick --out data/quick
                                    again on a finished one: its files checked against the
                                    manifest's checksums, damaged ones generated again
  dialmat data --task wording --preset tiny --out data/wording-tiny
                                    the text-classification task's examples and their shift
""",
    )
    data.add_argument("--task", default="dialgrid", help="a task that generates data")
    data.add_argument(
        "--preset",
        default=None,
        help="the task's data preset (default: its first; `dialmat tasks` lists them): dialgrid's "
        "quick (default), quick-template, quick-large-unseen, standard or tiny",
    )
    data.add_argument("--out", required=True, help="the dataset folder")
    data.add_argument("--jobs", type=int, default=None, help="worker processes (default: cores)")
    add_overrides(data, "KEY", "a config field, e.g. ambiguity=0.8, frame_size=112, seed=1")
    data.add_argument(
        "--restart",
        "--overwrite",
        dest="restart",
        action="store_true",
        help="replace a dataset of another config there (--overwrite: the same)",
    )
    add_progress(data)
    data.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.infra.folders import check_out
    from benchmarks.tasks import SPLITS, create_task
    from benchmarks.tasks.shift import format_stats, shift_stats
    from policies.overrides import parse_assignments

    task = create_task(args.task)
    if not task.presets:
        raise ValueError(f"task {args.task!r} does not generate data")
    args.preset = args.preset or task.presets[0]
    if args.preset not in task.presets:
        raise ValueError(
            f"task {args.task!r} has no preset {args.preset!r}; valid: " + ", ".join(task.presets)
        )
    if args.jobs is not None and args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    check_out(Path(args.out))
    try:
        manifest = task.generate(
            args.preset,
            args.out,
            jobs=args.jobs,
            progress=args.progress,
            overwrite=args.restart,
            verify=True,  # a finished dataset's files against the manifest's checksums
            **parse_assignments(args.overrides),
        )
    except TypeError as exc:  # a value of the wrong type for the task's config
        raise ValueError(str(exc)) from None
    describe = getattr(task, "describe", None)  # a task of examples, not trajectories, says
    if describe is not None:  # what it wrote and its shift itself
        print(describe(args.out, manifest))
        return 0
    for split, ids in manifest["splits"].items():
        episodes = manifest["subgoal_episodes"].get(split)
        extra = f", {episodes} subgoal episodes" if episodes is not None else ""
        print(f"{split:<13} {len(ids):>5} trajectories{extra}")
    for rel, problem in manifest.get("repaired", {}).items():
        print(f"repaired {rel} (it was {problem}): generated again, as recorded")
    checked = f", its {len(manifest['files'])} files checked" if "files" in manifest else ""
    print(f"wrote {args.out}{checked}\n")
    order = {split: i for i, split in enumerate(SPLITS)}  # the usual order, then any others
    others = sorted((s for s in manifest["splits"] if s != "train"), key=lambda s: order.get(s, 99))
    print(format_stats(shift_stats(task, args.out, others)))
    return 0
