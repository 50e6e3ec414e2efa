"""The `dialmat` command line (also `python -m benchmarks`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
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
  dialmat policies                  list the policy variants (DialMAT, baseline, ablations)
  dialmat train --variant dialmat --preset quick --seed 0 --out runs/dialmat-0
                                    train the performer (with MAT) and the Questioner
  dialmat train --variant baseline --preset quick --out runs/b0 --set train.epochs=4
                                    the same with an override of the preset's config
  dialmat eval --run runs/dialmat-0 --split pseudo_test
                                    online evaluation, the oracle answering the Questioner
  dialmat eval --run runs/dialmat-0 --split pseudo_test --questioner never
                                    the same performer, never asking
"""


ABLATE_EXAMPLES = """\
examples:
  dialmat ablate --preset quick --out results/quick
                      the seven variants x 3 seeds on the built-in task; the paper's table
  dialmat ablate --preset quick --out results/q --variants dialmat,dialmat-no-mat --seeds 0,1
                      a subset
  dialmat ablate --preset quick --out results/q4 --set train.epochs=4 --jobs 2
                      an override of every run, two runs at a time (default: one per core)
  dialmat report results/quick      re-render the table, CSV and plot from results.json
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
        choices=["all", "mat", "encoders", "tasks", "policies"],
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
    _add_overrides(data, "KEY", "a config field, e.g. ambiguity=0.8, frame_size=112, seed=1")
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

    policies = sub.add_parser("policies", help="list the policy variants (builds none)")
    policies.add_argument("pattern", nargs="?", default=None, help="fnmatch filter")
    policies.set_defaults(func=_policies)

    train = sub.add_parser(
        "train",
        help="train one run: performer (imitation, with MAT) then Questioner (supervised + RL)",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_argument("--variant", default="dialmat", help="see dialmat policies")
    train.add_argument("--task", default=None, help="the preset's task unless given")
    _add_run_options(train, "the run folder (resumed if it exists)")
    train.add_argument("--seed", type=int, default=0)
    _add_overrides(
        train,
        "SECTION.KEY",
        "a preset field: policy.d_model=32, train.epochs=4, questioner.rl_batch=8",
    )
    train.add_argument(
        "--device", default="cpu", help="cpu (default) or cuda; under torchrun cuda:LOCAL_RANK"
    )
    train.add_argument("--no-progress", dest="progress", action="store_false")
    train.set_defaults(func=_train)

    ab = sub.add_parser(
        "ablate",
        help="the main job: every variant x seed trained and evaluated, the paper's Table 1",
        epilog=ABLATE_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_run_options(ab, "the results folder (resumed if it exists)")
    ab.add_argument("--variants", default=None, help="comma-separated (default: all seven)")
    ab.add_argument("--seeds", default=None, help="comma-separated (default: 0..N-1 of the preset)")
    ab.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs in parallel processes, one thread each (default: the machine's cores)",
    )
    ab.add_argument("--task", default=None, help="the preset's task unless given (with --data)")
    ab.add_argument("--split", default="pseudo_test")
    ab.add_argument("--questioner", default="learned", help="learned (default), never, all, ...")
    ab.add_argument(
        "--restart", action="store_true", help="start over in a folder of another config"
    )
    ab.add_argument(
        "--results-format",
        default="markdown",
        choices=["markdown", "csv", "json"],
        help="what to print when done (all are written)",
    )
    _add_overrides(ab, "SECTION.KEY", "a preset field of every run, e.g. train.epochs=4")
    ab.add_argument("--no-progress", dest="progress", action="store_false")
    ab.set_defaults(func=_ablate)

    rep = sub.add_parser("report", help="re-render an ablation's table and plot from results.json")
    rep.add_argument("results", help="the results folder (or its results.json)")
    rep.add_argument("--results-format", default="markdown", choices=["markdown", "csv", "json"])
    rep.set_defaults(func=_report)

    ev = sub.add_parser(
        "eval",
        help="evaluate a trained run online on a split",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ev.add_argument("--run", required=True, help="a run folder made by dialmat train")
    ev.add_argument(
        "--split", default="pseudo_test", help="pseudo_test (default), pseudo_valid, ..."
    )
    ev.add_argument(
        "--questioner", default="learned", help="learned (default), never, all or appearance"
    )
    ev.add_argument("--episodes", type=int, default=None, help="only the first N episodes")
    ev.add_argument("--envs", type=int, default=None, help="episodes stepped together")
    ev.add_argument("--json", metavar="PATH", help="also write the result there ('-': stdout)")
    ev.add_argument("--no-progress", dest="progress", action="store_false")
    ev.set_defaults(func=_eval)
    return parser


def _add_run_options(parser: argparse.ArgumentParser, out_help: str) -> None:
    """--preset, --out and --data, as train and ablate both take them."""
    parser.add_argument(
        "--preset", default="quick", help="quick (default), standard, paper or tiny"
    )
    parser.add_argument("--out", required=True, help=out_help)
    parser.add_argument("--data", default=None, help="dataset folder (default: under DIALMAT_HOME)")


def _add_overrides(parser: argparse.ArgumentParser, key: str, what: str) -> None:
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar=f"{key}=VALUE",
        help=f"override {what} (repeatable)",
    )


def _policies(args: argparse.Namespace) -> int:
    from policies.variants import make_config, variant_infos

    rows = variant_infos(args.pattern)
    width = max([len(info.name) for info in rows] + [4])
    print(f"{'name':<{width}}  {'text':<20}  {'image':<20}  {'MAT sites':<16}  description")
    for info in rows:
        cfg = make_config(info.name)
        sites = ", ".join(cfg.mat_sites) or "none"
        text, image = " + ".join(cfg.text), " + ".join(cfg.image)
        print(f"{info.name:<{width}}  {text:<20}  {image:<20}  {sites:<16}  {info.description}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from benchmarks import run
    from benchmarks.presets import run_preset
    from policies.distributed import distributed
    from policies.variants import UnknownVariantError

    try:
        preset = run_preset(args.preset, _parse_overrides(args.overrides))
        if args.task is not None and args.task != preset.task:
            import dataclasses

            preset = dataclasses.replace(preset, task=args.task)
        with distributed(args.device) as device:
            info = run.train_run(
                args.variant, preset, args.seed, args.out, args.data, args.progress, device
            )
    except (UnknownVariantError, KeyError) as exc:
        raise SystemExit(f"dialmat train: {exc.args[0]}") from None
    except (ValueError, TypeError, FileNotFoundError) as exc:
        raise SystemExit(f"dialmat train: {exc}") from None
    import os

    if os.environ.get("RANK", "0") == "0":  # under torchrun, one line for the run
        print(f"trained {info['variant']} (seed {info['seed']}) in {args.out}")
    return 0


def _ablate(args: argparse.Namespace) -> int:
    from benchmarks import ablate
    from policies.variants import UnknownVariantError

    if args.jobs is not None and args.jobs < 1:
        raise SystemExit(f"dialmat ablate: --jobs must be >= 1, got {args.jobs}")
    jobs = args.jobs or os.cpu_count() or 1
    try:
        variants = tuple(_names(args.variants)) if args.variants else ablate.PAPER_VARIANTS
        count = ablate.SEEDS.get(args.preset, 3)
        seeds = tuple(int(s) for s in _names(args.seeds)) if args.seeds else tuple(range(count))
        config = ablate.AblationConfig(
            args.preset,
            variants,
            seeds,
            _parse_overrides(args.overrides),
            args.split,
            args.questioner,
            args.task,
        )
        results = ablate.ablate(config, args.out, jobs, args.restart, args.data, args.progress)
    except (UnknownVariantError, KeyError) as exc:
        raise SystemExit(f"dialmat ablate: {exc.args[0]}") from None
    except (ValueError, FileNotFoundError, ablate.RunFailedError) as exc:  # weights not on disk
        raise SystemExit(f"dialmat ablate: {exc}") from None
    _print_results(results, args.results_format, args.out)
    return 0


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from benchmarks import report

    path = Path(args.results)
    path = path / "results.json" if path.is_dir() else path
    if not path.is_file():
        raise SystemExit(f"dialmat report: {path} does not exist; run dialmat ablate first")
    try:
        results = json.loads(path.read_text())
        written = report.render(results, path.parent)
    except (ValueError, KeyError) as exc:
        raise SystemExit(f"dialmat report: {path} is not an ablation's results ({exc})") from None
    _print_results(results, args.results_format, path.parent)
    print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return 0


def _print_results(results: dict, fmt: str, out) -> None:
    from pathlib import Path

    from benchmarks import report

    if fmt == "json":
        print(
            json.dumps(
                {k: v for k, v in results.items() if k != "runs"}
                | {"table": report.table_rows(results)},
                indent=2,
            )
        )
    elif fmt == "csv":
        print((Path(out) / "results.csv").read_text(), end="")
    else:
        print(report.format_table(results))


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _eval(args: argparse.Namespace) -> int:
    from benchmarks import run
    from benchmarks.tasks import UnknownSplitError

    if args.questioner not in run.QUESTIONERS:
        raise SystemExit(
            f"dialmat eval: unknown questioner {args.questioner!r}; valid: "
            + ", ".join(run.QUESTIONERS)
        )
    try:
        result = run.eval_run(
            args.run, args.split, args.questioner, args.episodes, args.envs, args.progress
        )
    except (UnknownSplitError, ValueError) as exc:
        raise SystemExit(f"dialmat eval: {exc}") from None
    s = result["summary"]
    if args.json == "-":
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"{result['run']['variant']} on {args.split} ({s['episodes']} episodes, questioner "
        f"{args.questioner}): SR {s['sr']:.3f}  PWSR {s['pwsr']:.3f}  "
        f"questions/episode {s['questions_per_episode']:.2f}  "
        f"invalid {s['invalid_question_rate']:.2f}"
    )
    if args.json:
        from encoders.atomic import atomic_write_json

        atomic_write_json(args.json, result)
    return 0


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
    if args.suite in ("all", "policies"):
        from benchmarks import perf_policies

        kwargs = {"scale": 0.02, "batches": 3, "batch_size": 8, "episodes": 4, "envs": 4}
        kwargs["rounds"] = 1
        results["policies"] = perf_policies.run(**(kwargs if args.quick else {}))
        tables.append(perf_policies.format_table(results["policies"]))
    if args.suite == "all":
        from benchmarks.perf_summary import format_summary, summary_rows

        tables.append(format_summary(results))
        results["summary"] = [
            {"measurement": m, "ratio": r, "of": k} for m, r, k in summary_rows(results)
        ]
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
