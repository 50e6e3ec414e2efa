"""The ablation runner: every variant x seed a full run (train, Questioner, evaluate), in parallel.

`RESULTS/ablate.json` is the ablation's config; a folder holding another is refused unless asked
to start over. Shared stages come first, once: the dataset, then the feature cache of every
encoder the variants use. Each run lives in `RESULTS/runs/<variant>-s<seed>/` (resumable on its
own, see `benchmarks.run`) and counts as done when its evaluation file exists, so a killed
ablation rerun with the same arguments skips finished runs and resumes the others.
`results.json` is rewritten (atomically) as runs finish; the table, CSV and plot come from it.
A folder carried to another machine without its runs/ (results.json alone, either form, with
ablate.json) resumes too: a run results.json holds, finished and of the config resolved now,
gets its evaluation file back from it and is not run again.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks import paired, report, results_file, run
from benchmarks.config import RunConfig, home, preset_info, resolve
from benchmarks.console import STAGES, run_line, say, stage
from benchmarks.launchers import Launcher, RunTask, describe
from benchmarks.launchers.local import LocalLauncher
from benchmarks.lock import folder_lock
from benchmarks.policy_data import demos_from_episodes, make_spec
from benchmarks.tasks import TaskUnsupportedError, create_task
from benchmarks.tracking import Tracking
from encoders.shared.atomic import atomic_write_json
from encoders.shared.progress import progress_bar
from policies.data import Vocab, all_texts, cap_demos
from policies.features import FeatureTables, Featurizer
from policies.overrides import differences, merge, to_data
from policies.policy import Performer

SHARED_SPLITS = ("train", "pseudo_valid")  # the splits whose features every run reads


class AblationFolderError(ValueError):
    """The results folder holds an ablation of another config."""


class RunFailedError(RuntimeError):
    """One run of the ablation raised; the others were cancelled or kept."""


@dataclass(frozen=True)
class AblationConfig:
    """What an ablation is: every variant x seed of one preset, with the same overrides.

    `variants=()` takes the preset's variants and `seeds=()` its number of seeds (0..N-1), as
    registered (`preset_info`); `runs()` resolves every run's
    `RunConfig` once, here, and those configs are what the workers receive.
    """

    preset: str = "quick"
    variants: tuple[str, ...] = ()
    seeds: tuple[int, ...] = ()
    overrides: dict[str, Any] = field(default_factory=dict)  # --set key=value, nested
    split: str = "pseudo_test"
    questioner: str = "learned"

    def __post_init__(self) -> None:
        object.__setattr__(self, "overrides", merge(self.overrides))
        info = preset_info(self.preset)  # an unknown preset fails here
        if not self.variants:
            object.__setattr__(self, "variants", tuple(info.variants))
        if not self.seeds:
            object.__setattr__(self, "seeds", tuple(range(info.seeds)))

    def runs(self) -> dict[tuple[str, int], RunConfig]:
        """(variant, seed) -> that run's config, resolved once."""
        return {
            (v, s): resolve(self.preset, v, s, self.overrides)
            for v in self.variants
            for s in self.seeds
        }

    def check(self) -> dict[tuple[str, int], RunConfig]:
        """Every name and value, before any work; returns the runs' configs."""
        if not self.variants or not self.seeds:
            raise ValueError("an ablation needs at least one variant and one seed")
        if len(set(self.variants)) != len(self.variants) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError("a variant or seed is given twice")
        if self.questioner not in run.QUESTIONERS:
            raise ValueError(
                f"unknown questioner {self.questioner!r}; valid: {', '.join(run.QUESTIONERS)}"
            )
        runs = self.runs()  # an unknown variant, key or value fails here
        first = next(iter(runs.values()))
        task = create_task(first.task.name)  # and an unknown task here
        try:
            task.make_env()  # every run evaluates online: a task without an env fails now
        except TaskUnsupportedError as exc:
            raise ValueError(f"the ablation evaluates online, and {exc}") from None
        run.check_data(first, task)
        run.check_split(first, self.split)  # a misspelt split fails now, not after training
        run.check_encoders(runs.values())
        return runs

    def to_dict(self) -> dict[str, Any]:
        return to_data(self)


def run_dir(out: Path, variant: str, seed: int) -> Path:
    return out / "runs" / f"{variant}-s{seed}"


def ablate(
    config: AblationConfig,
    out: str | Path,
    jobs: int = 1,
    restart: bool = False,
    progress: bool = True,
    references: Sequence[str] = paired.REFERENCES,
    device: str = "cpu",
    launcher: Launcher | None = None,
    track: Tracking | None = None,
) -> dict[str, Any]:
    """Run (or finish) the ablation in `out`; returns the results (also in results.json), with
    every variant's paired differences against each of `references` that it ran. Every run
    trains and evaluates on `device`, `jobs` at a time in local processes, or as `launcher`
    places them (`benchmarks.launchers`: a Ray cluster's tasks). With `track`, each run logs
    to MLflow (by default a SQLite store, `out/mlflow.db`) or TensorBoard as it trains."""
    runs = config.check()
    out = Path(out)
    run.check_out(out)
    if track:
        track.check()  # its library installed, before any work
    launcher = launcher or LocalLauncher(jobs)
    launcher.check(device)  # the device here, or Ray's cluster and its resources
    try:
        with folder_lock(out):  # a second ablate (even --restart) is refused while it runs
            if track:
                track = track.under(out)
                track.prepare()
            return _ablate(
                config, out, runs, launcher, restart, progress, references, device, track
            )
    finally:
        launcher.close()


def _ablate(
    config, out, runs, launcher, restart, progress, references, device, track
) -> dict[str, Any]:
    _claim(out, config, restart, write=False)  # a folder of another ablation: refused now
    first = next(iter(runs.values()))
    task = create_task(first.task.name)
    with stage("data", f"{first.task.name} {first.task.preset} in {first.data}", progress):
        run.prepare_data(first, task, progress)
    splits = _feature_splits(config, first)
    with stage("features", f"every encoder's, of {' and '.join(splits)}, cached", progress):
        _features(task, runs.values(), splits, progress)
    # ablate.json once every input has been read and every variant built (_features): a
    # damaged dataset or a method that cannot be built leaves nothing to refuse the fix with
    _claim(out, config, restart)
    restored = _restore(config, out, runs)
    if restored:
        say(f"   {len(restored)} finished runs restored from {out / 'results.json'}", progress)
    todo = [key for key in runs if not _done(config, run_dir(out, *key), runs[key])]
    # The longest first (MAT's extra passes), so that the last runs to finish are short ones.
    todo.sort(key=lambda key: not runs[key].policy.mat.sites)
    detail = (
        f"{len(config.variants)} variants x {len(config.seeds)} seeds, {len(todo)} to run, "
        f"{launcher.describe(len(todo))}"
    )
    with stage("runs", detail, progress):
        if todo:
            _run_all(config, out, runs, todo, launcher, progress, device, track)
    with stage("report", "paired comparisons, table, CSV and plot", progress):
        results = collect(config, out, runs, references)
        report.render(results, out)
    return results


def _run_all(config, out, runs, todo, launcher, progress, device, track) -> None:
    """The runs in `todo`, as `launcher` places them; a line per finished run, and a bar
    counting the stages (performer, Questioner, evaluation) the run folders show done."""
    bar = progress_bar(
        total=len(STAGES) * len(runs),
        initial=len(STAGES) * (len(runs) - len(todo)),
        desc="ablation stages",
        unit="stage",
        disable=not progress,
    )
    where = dict(split=config.split, questioner=config.questioner, device=device, track=track)
    tasks = [RunTask(v, s, runs[v, s], str(run_dir(out, v, s)), **where) for v, s in todo]

    def finished(task: RunTask, seconds: float) -> None:
        results = collect(config, out, runs)  # reads the run's eval file, once
        entry = next(
            r for r in results["runs"] if (r["variant"], r["seed"]) == (task.variant, task.seed)
        )
        say(run_line(task.variant, task.seed, entry["summary"], seconds), progress)

    try:
        failures = launcher.run(tasks, finished, bar)
    finally:
        bar.close()
    if failures:
        raise RunFailedError(describe(failures, out)) from failures[0].error


def _feature_splits(config: AblationConfig, first: RunConfig) -> tuple[str, ...]:
    """The splits every run reads features of: train and pseudo_valid, and the evaluated split
    when robust accuracy is measured on its demos."""
    extra = first.eval.robust_radii and config.split not in SHARED_SPLITS
    return (*SHARED_SPLITS, config.split) if extra else SHARED_SPLITS


def _features(task, configs, splits: Sequence[str], progress: bool) -> None:
    """The feature cache of every encoder the runs use, of `splits`: the same tables train_run
    and the robust evaluation build (train as capped), so that every run's lookups are cache
    hits (and no two runs in parallel encode the same split). Every variant's performer and
    MAT sites are built once too, so that one that cannot be fails before any run starts."""
    first = next(iter(configs))
    data = Path(first.data)
    splits = {s: demos_from_episodes(task.load(data, s).episodes(), task) for s in splits}
    vocab = Vocab.build(all_texts(splits["train"]))
    seen = set()
    for config in configs:
        cfg, cap = config.policy, config.train.max_demos
        key = (cfg.text, cfg.image, cfg.encoders, cfg.encoder_options, cfg.image_grid, cap)
        if key not in seen:
            seen.add(key)
            featurizer = Featurizer(cfg, vocab)
            for split, demos in splits.items():
                demos = cap_demos(demos, cap) if split == "train" else demos
                FeatureTables(featurizer, demos, home() / "features", progress, split)
    built = set()
    for config in configs:
        if config.variant not in built:  # a variant's runs differ in their seeds alone
            built.add(config.variant)
            train = cap_demos(splits["train"], config.train.max_demos)
            spec = make_spec(config.variant, config.policy, task, train)
            run.check_mat(Performer(spec), config.seed)


def _eval_file(config: AblationConfig, folder: Path) -> Path:
    return run.eval_file(folder, config.split, config.questioner)


def _done(config: AblationConfig, folder: Path, run_config: RunConfig) -> bool:
    """Evaluated, with robust accuracy if the run's config asks for it (an evaluation from
    before it was measured gains it, without training or evaluating online again)."""
    path = _eval_file(config, folder)
    if not path.exists():
        return False
    return not run_config.eval.robust_radii or "robust" in json.loads(path.read_text())


def _restore(
    config: AblationConfig, out: Path, runs: dict[tuple[str, int], RunConfig]
) -> list[tuple[str, int]]:
    """The runs that `out/results.json` holds finished, with the config resolved for them now,
    but whose folders have no evaluation file (runs/ was not carried along): each gets its
    evaluation file back from the record, so that it counts as done and is collected as it was.
    A run whose config has changed since (another preset table, another default) runs again."""
    path = out / "results.json"
    if not path.is_file():
        return []
    restored = []
    for entry in results_file.load(path)["runs"]:  # of this ablation: _claim checked
        key = (entry["variant"], entry["seed"])
        if key not in runs or not entry.get("summary"):
            continue
        target = _eval_file(config, run_dir(out, *key))
        if target.exists() or entry.get("config") != to_data(runs[key]):
            continue
        result = {
            "run": {"format": run.FORMAT, "config": entry["config"]},
            "split": config.split,
            "questioner": config.questioner,
            **{k: entry[k] for k in ("summary", "episodes", "robust") if k in entry},
            "restored_from": "results.json",
        }
        atomic_write_json(target, result)
        restored.append(key)
    return restored


def collect(
    config: AblationConfig,
    out: Path,
    runs: dict[tuple[str, int], RunConfig],
    references: Sequence[str] | None = None,
) -> dict[str, Any]:
    """results.json from what has finished: per run its config, metrics and every episode's
    outcome; per variant its Table 1 label and the paper's numbers, in the table's order; and,
    given `references`, the paired comparisons (seconds of bootstrap: the final collect only,
    so that the parent does not take a core from the runs)."""
    entries = []
    for (variant, seed), run_config in runs.items():
        path = _eval_file(config, run_dir(out, variant, seed))
        entry: dict[str, Any] = {"variant": variant, "seed": seed, "config": to_data(run_config)}
        if path.exists():
            result = json.loads(path.read_text())
            entry.update(summary=result["summary"], episodes=result["episodes"])
            if "robust" in result:
                entry["robust"] = result["robust"]
        entries.append(entry)
    table = report.variant_rows(config.variants)
    results = {
        "format": 2,
        "config": config.to_dict(),
        "variants": table,
        "runs": entries,
        "versions": run.versions(),
        "git_commit": _git_commit(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
        },
    }
    if references is not None:
        results["comparisons"] = paired.compare(results, references)
    atomic_write_json(out / "results.json", results)
    return results


def _claim(out: Path, config: AblationConfig, restart: bool, write: bool = True) -> None:
    """The folder for this ablation: refused if its ablate.json, or the results.json that runs
    are restored from, is another ablation's; emptied of those with `restart`. Without
    `write`, only the refusal: nothing is changed."""
    path, record = out / "ablate.json", out / "results.json"
    mine = config.to_dict()
    for name, theirs in (
        (path, json.loads(path.read_text()) if path.exists() else mine),
        (record, results_file.load(record)["config"] if record.exists() else mine),
    ):
        if theirs != mine:
            if not restart:
                diff = differences(mine, theirs)
                raise AblationFolderError(
                    f"{name} is of an ablation of another config (differs in: "
                    f"{', '.join(diff)}); pass --restart to start over there, or another --out"
                )
            if write:
                shutil.rmtree(out / "runs", ignore_errors=True)
                record.unlink(missing_ok=True)  # not a record to restore from
    if write:
        atomic_write_json(path, mine)


def _git_commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        proc = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True
        )
    except OSError:
        return None
    return proc.stdout.strip() or None
