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
  dialmat tasks                     list tasks, their presets and plugin
  dialmat data --preset quick --out data/quick
                                    generate the built-in dialgrid dataset (resumes if killed)
  dialmat data --preset quick --out data/q2 --set ambiguity=0.8 --set seed=1
                                    the same with overrides of the preset's config
  dialmat scripted data/quick       score the expert, random and scripted agents on its splits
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
        choices=["all", "mat", "encoders", "tasks"],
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

    tasks = sub.add_parser("tasks", help="list the registered tasks (builds none)")
    tasks.set_defaults(func=_tasks)

    data = sub.add_parser(
        "data",
        help="generate a task's dataset (traj_data.json + frames), in parallel, resumable",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    data.add_argument("--task", default="dialgrid", help="a task that generates data")
    data.add_argument("--preset", default="quick", help="quick (default), standard or tiny")
    data.add_argument("--out", required=True, help="the dataset folder")
    data.add_argument("--jobs", type=int, default=None, help="worker processes (default: cores)")
    data.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. ambiguity=0.8, frame_size=112, seed=1",
    )
    data.add_argument(
        "--overwrite", action="store_true", help="replace a dataset of another config"
    )
    data.add_argument("--no-progress", dest="progress", action="store_false")
    data.set_defaults(func=_data)

    scripted = sub.add_parser("scripted", help="score dialgrid's scripted agents on a dataset")
    scripted.add_argument("root", help="a dialgrid dataset folder")
    scripted.add_argument(
        "--splits", default="train,valid_seen,valid_unseen,pseudo_valid,pseudo_test"
    )
    scripted.add_argument("--episodes", type=int, default=200, help="per split (default 200)")
    scripted.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    scripted.set_defaults(func=_scripted)
    return parser


def _tasks(args: argparse.Namespace) -> int:
    from benchmarks.tasks import task_infos

    rows = task_infos()
    print(f"{'name':<10}  {'presets':<22}  {'plugin':<28}  description")
    for info in rows:
        presets = ", ".join(info.factory().presets) or "-"
        plugin = info.plugin + (f" ({info.distribution})" if info.distribution else "")
        print(f"{info.name:<10}  {presets:<22}  {plugin:<28}  {info.description}")
    return 0


def _parse_overrides(pairs: list[str]) -> dict:
    values = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"dialmat: --set wants KEY=VALUE, got {pair!r}")
        try:
            values[key] = json.loads(text)
        except json.JSONDecodeError:
            values[key] = text
    return values


def _data(args: argparse.Namespace) -> int:
    from benchmarks.tasks import UnknownTaskError, create_task

    try:
        task = create_task(args.task)
    except UnknownTaskError as exc:
        raise SystemExit(f"dialmat data: {exc}") from None
    if not task.presets:
        raise SystemExit(f"dialmat data: task {args.task!r} does not generate data")
    if args.preset not in task.presets:
        raise SystemExit(
            f"dialmat data: task {args.task!r} has no preset {args.preset!r}; valid: "
            + ", ".join(task.presets)
        )
    if args.jobs is not None and args.jobs < 1:
        raise SystemExit(f"dialmat data: --jobs must be >= 1, got {args.jobs}")
    try:
        manifest = task.generate(
            args.preset,
            args.out,
            jobs=args.jobs,
            progress=args.progress,
            overwrite=args.overwrite,
            **_parse_overrides(args.overrides),
        )
    except (ValueError, TypeError) as exc:
        raise SystemExit(f"dialmat data: {exc}") from None
    for split, ids in manifest["splits"].items():
        episodes = manifest["subgoal_episodes"].get(split)
        extra = f", {episodes} subgoal episodes" if episodes is not None else ""
        print(f"{split:<13} {len(ids):>5} trajectories{extra}")
    print(f"wrote {args.out}")
    return 0


def _scripted(args: argparse.Namespace) -> int:
    from benchmarks import task_check
    from benchmarks.tasks import UnknownSplitError
    from encoders.atomic import atomic_write_json

    try:
        results = task_check.run(args.root, args.splits.split(","), args.episodes)
    except (UnknownSplitError, FileNotFoundError) as exc:
        raise SystemExit(f"dialmat scripted: {exc}") from None
    print(task_check.format_table(results))
    if args.json:
        atomic_write_json(args.json, results)
    return 0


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
    if args.suite in ("all", "tasks"):
        from benchmarks import perf_tasks

        kwargs = {"per_level": 10, "rounds": 1} if args.quick else {}
        results["tasks"] = perf_tasks.run(**kwargs)
        tables.append(perf_tasks.format_table(results["tasks"]))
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
