"""The ablation runner: every variant x seed a full run (train, evaluate), in parallel.

What a run is comes from the preset's kind (`benchmarks.kinds`: an embodied policy trained on
episodes, or a language model fine-tuned through the Hugging Face Trainer); everything here is
the same for every kind. `RESULTS/ablate.json` is the ablation's config; a folder holding
another is refused unless asked to start over. Shared stages come first, once (the kind's: for
the embodied kind the dataset, then the feature cache of every encoder the variants use). Each
run lives in `RESULTS/runs/<variant>-s<seed>/` (resumable on its own, as its kind makes it:
`benchmarks.kinds.embodied.train`) and counts as done when its evaluation file exists, so a
killed ablation rerun with the same arguments skips finished runs and resumes the others.
`results.json` is rewritten (atomically) as runs finish; the table, CSV and plot come from it.
A folder carried to another machine without its runs/ (results.json alone, either form, with
ablate.json) resumes too: a run results.json holds, finished and of the config resolved now,
gets its evaluation file back from it and is not run again. A damaged results.json is rebuilt
from runs/ when every run's evaluation file is there, and a damaged ablate.json written again
from an intact results.json; otherwise the damaged file is refused, naming the fix.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.config import preset_info
from benchmarks.infra.console import run_line, say, stage
from benchmarks.infra.folders import check_out, versions
from benchmarks.infra.lock import folder_lock
from benchmarks.infra.tracking import Tracking
from benchmarks.kinds import RunKind, get_kind
from benchmarks.results import report, store
from benchmarks.runner.launchers import Launcher, RunTask, describe
from benchmarks.runner.launchers.local import LocalLauncher
from benchmarks.stats import paired
from encoders.progress import progress_bar
from mat.shared.atomic import DamagedFileError, atomic_write_json, read_json, set_aside
from policies.overrides import differences, merge, to_data


class AblationFolderError(ValueError):
    """The results folder holds an ablation of another config."""


class RunFailedError(RuntimeError):
    """One run of the ablation raised; the others were cancelled or kept."""


@dataclass(frozen=True)
class AblationConfig:
    """What an ablation is: every variant x seed of one preset, with the same overrides.

    `variants=()` takes the preset's variants and `seeds=()` its number of seeds (0..N-1), as
    registered (`preset_info`), and `split=""` the kind's default split; `runs()` resolves
    every run's config (the kind's: a `RunConfig` for the embodied kind) once, here, and those
    configs are what the workers receive.
    """

    preset: str = "quick"
    variants: tuple[str, ...] = ()
    seeds: tuple[int, ...] = ()
    overrides: dict[str, Any] = field(default_factory=dict)  # --set key=value, nested
    split: str = ""  # the kind's default (embodied: pseudo_test)
    questioner: str = "learned"

    def __post_init__(self) -> None:
        object.__setattr__(self, "overrides", merge(self.overrides))
        info = preset_info(self.preset)  # an unknown preset fails here
        if not self.split:
            object.__setattr__(self, "split", self.kind.default_split)
        if not self.variants:
            object.__setattr__(self, "variants", tuple(info.variants))
        if not self.seeds:
            object.__setattr__(self, "seeds", tuple(range(info.seeds)))

    @property
    def kind(self) -> RunKind:
        """The kind of run the preset's runs are (`benchmarks.kinds`)."""
        return get_kind(preset_info(self.preset).kind)

    def runs(self) -> dict[tuple[str, int], Any]:
        """(variant, seed) -> that run's config, resolved once."""
        kind = self.kind
        return {
            (v, s): kind.resolve(self.preset, v, s, self.overrides)
            for v in self.variants
            for s in self.seeds
        }

    def check(self) -> dict[tuple[str, int], Any]:
        """Every name and value, before any work; returns the runs' configs."""
        if not self.variants or not self.seeds:
            raise ValueError("an ablation needs at least one variant and one seed")
        if len(set(self.variants)) != len(self.variants) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError("a variant or seed is given twice")
        runs = self.runs()  # an unknown variant, key or value fails here
        self.kind.check(runs, self.split, self.questioner)
        return runs

    def to_dict(self) -> dict[str, Any]:
        return to_data(self)


def run_dir(out: Path, variant: str, seed: int) -> Path:
    """The folder of one run of an ablation: `out/runs/VARIANT-sSEED`.

    Args:
        out: the ablation's folder.
        variant: the run's variant.
        seed: the run's seed.
    """
    return out / "runs" / f"{variant}-s{seed}"


def ablate(
    config: AblationConfig,
    out: str | Path,
    jobs: int = 1,
    restart: bool = False,
    progress: bool = True,
    references: Sequence[str] | None = None,
    device: str = "cpu",
    launcher: Launcher | None = None,
    track: Tracking | None = None,
) -> dict[str, Any]:
    """Run (or finish) the ablation in `out`; returns the results (also in results.json), with
    every variant's paired differences against each of `references` that it ran (default: the
    preset's, else its kind's). Every run
    trains and evaluates on `device`, `jobs` at a time in local processes, or as `launcher`
    places them (`benchmarks.runner.launchers`: a Ray cluster's tasks). With `track`, each run logs
    to MLflow (by default a SQLite store, `out/mlflow.db`) or TensorBoard as it trains.

    Args:
        config: the ablation: preset, variants, seeds, split, questioner and overrides.
        out: the ablation's folder (results.json, runs/).
        jobs: runs at a time in local processes (without `launcher`).
        restart: start over in a folder of another ablation's config, instead of refusing it.
        progress: print each stage and show progress bars.
        references: the arms compared against; None for the preset's, else its kind's.
        device: where each run trains and evaluates, e.g. "cpu" or "cuda".
        launcher: where the runs go (e.g. a Ray cluster); None for `jobs` local processes.
        track: MLflow or TensorBoard logging of each run; None for none.
    """
    runs = config.check()
    if references is None:
        references = preset_info(config.preset).references or config.kind.references
    out = Path(out)
    check_out(out)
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
    _claim(out, config, runs, restart, write=False)  # a folder of another ablation: refused now
    kind = config.kind
    kind.prepare(runs, config.split, progress)  # the data, the caches: each its own stage
    # ablate.json once every input has been read and every variant built (prepare): a
    # damaged dataset or a method that cannot be built leaves nothing to refuse the fix with
    _claim(out, config, runs, restart)
    restored = _restore(config, out, runs)
    if restored:
        say(f"   {len(restored)} finished runs restored from {out / 'results.json'}", progress)
    todo = [key for key in runs if not _done(config, key, runs[key], out)]
    todo.sort(key=lambda key: not kind.first(runs[key]))  # the longest first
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
    counting the stages (for the embodied kind: performer, Questioner, evaluation) that the
    run folders show done."""
    kind = config.kind
    bar = progress_bar(
        total=len(kind.stages) * len(runs),
        initial=len(kind.stages) * (len(runs) - len(todo)),
        desc="ablation stages",
        unit="stage",
        disable=not progress,
    )
    where = dict(split=config.split, questioner=config.questioner, device=device, track=track)
    tasks = [
        RunTask(v, s, runs[v, s], str(run_dir(out, v, s)), **where, kind=kind.name) for v, s in todo
    ]

    def finished(task: RunTask, seconds: float) -> None:
        results = collect(config, out, runs)  # reads the run's eval file, once
        entry = next(
            r for r in results["runs"] if (r["variant"], r["seed"]) == (task.variant, task.seed)
        )
        say(run_line(task.variant, task.seed, kind.run_line(entry["summary"]), seconds), progress)

    try:
        failures = launcher.run(tasks, finished, bar)
    finally:
        bar.close()
    if failures:
        raise RunFailedError(describe(failures, out)) from failures[0].error


def _eval_file(config: AblationConfig, folder: Path) -> Path:
    return config.kind.eval_file(folder, config.split, config.questioner)


def _done(config: AblationConfig, key: tuple[str, int], run_config: Any, out: Path) -> bool:
    return config.kind.done(run_dir(out, *key), run_config, config.split, config.questioner)


OUTCOMES = ("summary", "episodes", "units", "robust")  # what an eval file holds of a run's


def _restore(
    config: AblationConfig, out: Path, runs: dict[tuple[str, int], Any]
) -> list[tuple[str, int]]:
    """The runs that `out/results.json` holds finished, with the config resolved for them now,
    but whose folders have no evaluation file (runs/ was not carried along): each gets its
    evaluation file back from the record, so that it counts as done and is collected as it was.
    A run whose config has changed since (another preset table, another default) runs again."""
    path = out / "results.json"
    if not path.is_file():
        return []
    restored = []
    for entry in store.load(path)["runs"]:  # of this ablation: _claim checked
        key = (entry["variant"], entry["seed"])
        if key not in runs or not entry.get("summary"):
            continue
        target = _eval_file(config, run_dir(out, *key))
        if target.exists() or entry.get("config") != to_data(runs[key]):
            continue
        result = {
            "run": {"format": config.kind.run_format, "config": entry["config"]},
            "split": config.split,
            "questioner": config.questioner,
            **{k: entry[k] for k in OUTCOMES if k in entry},
            "restored_from": "results.json",
        }
        atomic_write_json(target, result)
        restored.append(key)
    return restored


def collect(
    config: AblationConfig,
    out: Path,
    runs: dict[tuple[str, int], Any],
    references: Sequence[str] | None = None,
) -> dict[str, Any]:
    """results.json from what has finished: per run its config, metrics and every unit's
    outcome (episode, example); per variant its label (Table 1's) and the paper's numbers, in
    the table's order; and, given `references`, the paired comparisons (seconds of bootstrap:
    the final collect only, so that the parent does not take a core from the runs)."""
    kind = config.kind
    entries = []
    for (variant, seed), run_config in runs.items():
        path = _eval_file(config, run_dir(out, variant, seed))
        entry: dict[str, Any] = {"variant": variant, "seed": seed, "config": to_data(run_config)}
        if path.exists():
            result = read_json(path, EVAL_FIX)
            entry.update({k: result[k] for k in OUTCOMES if k in result})
        entries.append(entry)
    results = {
        "format": 2,
        "kind": kind.name,
        "config": config.to_dict(),
        "variants": kind.arm_rows(config.variants),
        "runs": entries,
        "versions": versions(),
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


# what to do about a damaged file of the folder (or what was done about it)
EVAL_FIX = "remove its run's folder and run the same command again: that run is run again"
ABLATE_FIX = (
    "nothing else here records this folder's ablation: pass --restart to start over there, "
    "or another --out"
)
REWRITTEN = "written again from results.json, which records the same ablation"
RESULTS_FIX = (
    "the runs it holds that runs/ lacks cannot be restored from it: put back a good copy, or "
    "remove it to run them again"
)
REBUILT = "set aside as results.json.damaged, and rebuilt from runs/"


def _claim(
    out: Path, config: AblationConfig, runs: dict, restart: bool, write: bool = True
) -> None:
    """The folder for this ablation: refused if its ablate.json, or the results.json that runs
    are restored from, is another ablation's; emptied of those with `restart`. Without
    `write`, only the refusal: nothing is changed."""
    path, record = out / "ablate.json", out / "results.json"
    mine = config.to_dict()
    for name, theirs in _recorded(out, config, runs, restart, write).items():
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


def _recorded(out: Path, config: AblationConfig, runs: dict, restart: bool, write: bool) -> dict:
    """The ablation config that ablate.json and results.json each record (this one's where
    there is none). A damaged one is left out of the check where the folder still holds what
    it held: results.json when every run's evaluation file is in runs/ (it is set aside, with
    `write`, and rebuilt), ablate.json when results.json is intact (it is written again).
    Otherwise it is refused, naming it and the fix, or with `restart` another ablation's
    (None), which clears the folder."""
    path, record = out / "ablate.json", out / "results.json"
    mine = config.to_dict()
    found = {path: mine, record: mine}
    intact = False
    if record.exists():
        complete = all(_eval_file(config, run_dir(out, *key)).exists() for key in runs)
        fix = REBUILT if complete else RESULTS_FIX
        try:
            found[record] = store.load(record, fix)["config"]
            intact = True
        except DamagedFileError as exc:
            if not (complete or restart):
                raise
            found[record] = mine if complete else None
            if complete and write:
                set_aside(record, str(exc))
    if path.exists():
        try:
            found[path] = read_json(path, REWRITTEN if intact else ABLATE_FIX)
        except DamagedFileError as exc:
            if not (intact or restart):
                raise
            found[path] = mine if intact else None
            if intact and write:
                warnings.warn(str(exc), stacklevel=2)
    return found


def _git_commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        proc = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True
        )
    except OSError:
        return None
    return proc.stdout.strip() or None
