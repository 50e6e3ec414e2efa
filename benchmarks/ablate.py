"""The ablation runner: every variant x seed a full run (train, Questioner, evaluate), in parallel.

`RESULTS/ablate.json` is the ablation's config; a folder holding another is refused unless asked
to start over. Shared stages come first, once: the dataset, then the feature cache of every
encoder the variants use. Each run lives in `RESULTS/runs/<variant>-s<seed>/` (resumable on its
own, see `benchmarks.run`) and counts as done when its evaluation file exists, so a killed
ablation rerun with the same arguments skips finished runs and resumes the others.
`results.json` is rewritten (atomically) as runs finish; the table, CSV and plot come from it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import subprocess
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tqdm import tqdm

from benchmarks import report, run
from benchmarks.presets import RunPreset, check_weights, run_preset
from benchmarks.tasks import TaskUnsupportedError, create_task
from encoders.atomic import atomic_write_json
from policies.variants import make_config, variant_info

PAPER_VARIANTS = (
    "baseline",
    "dialmat-no-mat",
    "dialmat-clip-text",
    "dialmat-mat-action",
    "dialmat",
    "dialmat-mat-text",
    "dialmat-mat-image",
)
SEEDS = {"quick": 3, "standard": 5, "paper": 3, "tiny": 2}  # default number of seeds per preset
SHARED_SPLITS = ("train", "pseudo_valid")  # the splits whose features every run reads


class AblationFolderError(ValueError):
    """The results folder holds an ablation of another config."""


class RunFailedError(RuntimeError):
    """One run of the ablation raised; the others were cancelled or kept."""


@dataclass(frozen=True)
class AblationConfig:
    preset: str = "quick"
    variants: tuple[str, ...] = PAPER_VARIANTS
    seeds: tuple[int, ...] = (0, 1, 2)
    overrides: dict[str, Any] = field(default_factory=dict)  # --set section.field=value
    split: str = "pseudo_test"
    questioner: str = "learned"
    task: str | None = None  # the preset's own task unless given (another registered task)

    def resolved_preset(self) -> RunPreset:
        """The preset every run uses: overrides applied, the task replaced if given."""
        preset = run_preset(self.preset, self.overrides)
        return dataclasses.replace(preset, task=self.task) if self.task else preset

    def check(self) -> None:
        """Every name and value, before any work."""
        preset = self.resolved_preset()  # an unknown preset or override fails here
        task = create_task(preset.task)  # and an unknown task here
        try:
            task.make_env()  # every run evaluates online: a task without an env fails now
        except TaskUnsupportedError as exc:
            raise ValueError(f"the ablation evaluates online, and {exc}") from None
        for variant in self.variants:
            variant_info(variant)
        if not self.variants or not self.seeds:
            raise ValueError("an ablation needs at least one variant and one seed")
        if len(set(self.variants)) != len(self.variants) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError("a variant or seed is given twice")
        if self.questioner not in run.QUESTIONERS:
            raise ValueError(
                f"unknown questioner {self.questioner!r}; valid: {', '.join(run.QUESTIONERS)}"
            )
        check_weights(preset, self.variants)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["variants"], d["seeds"] = list(self.variants), list(self.seeds)
        return d


def run_dir(out: Path, variant: str, seed: int) -> Path:
    return out / "runs" / f"{variant}-s{seed}"


def ablate(
    config: AblationConfig,
    out: str | Path,
    jobs: int = 1,
    restart: bool = False,
    data: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or finish) the ablation in `out`; returns the results (also in results.json)."""
    config.check()
    out = Path(out)
    preset = config.resolved_preset()
    if data is None and not create_task(preset.task).presets:
        raise ValueError(f"task {preset.task!r} generates no data: pass its data with --data")
    _claim(out, config, restart)
    data = Path(data) if data is not None else run.default_data(preset)
    _shared_stages(config, preset, data, progress)
    todo = [
        (v, s)
        for v in config.variants
        for s in config.seeds
        if not _eval_file(config, run_dir(out, v, s)).exists()
    ]
    # The longest first (MAT's extra passes), so that the last runs to finish are short ones.
    todo.sort(key=lambda run_: not make_config(run_[0], **preset.policy).mat_sites)
    total = len(config.variants) * len(config.seeds)
    bar = tqdm(
        total=total,
        initial=total - len(todo),
        desc="ablation runs",
        unit="run",
        disable=not progress,
    )
    results = collect(config, out)
    if todo:
        ctx = get_context("spawn")  # fresh interpreters: no torch state shared with the parent
        # A fresh process per run, too: a worker reused for run after run grew to 2 GB and ran
        # its later evaluations 2x slower than a fresh process did, on the same episodes.
        with ProcessPoolExecutor(jobs, mp_context=ctx, max_tasks_per_child=1) as pool:
            futures = {
                pool.submit(_one, config, v, s, str(run_dir(out, v, s)), str(data)): (v, s)
                for v, s in todo
            }
            for future in as_completed(futures):
                try:
                    future.result()
                except Exception as exc:  # stop at once, naming the run; finished runs stay
                    for other in futures:
                        other.cancel()
                    variant, seed = futures[future]
                    raise RunFailedError(
                        f"run {variant} seed {seed} failed ({type(exc).__name__}: {exc}); its "
                        f"folder is {run_dir(out, variant, seed)}. Finished runs are kept: the "
                        f"same command resumes"
                    ) from exc
                results = collect(config, out)
                bar.update(1)
    bar.close()
    report.render(results, out)
    return results


def _one(config: AblationConfig, variant: str, seed: int, folder: str, data: str) -> None:
    import torch

    torch.set_num_threads(1)  # runs are the parallelism; threads would fight over the cores
    run.train_run(variant, config.resolved_preset(), seed, folder, data, progress=False)
    run.eval_run(folder, config.split, config.questioner, progress=False)


def _shared_stages(config: AblationConfig, preset, data: Path, progress: bool) -> None:
    """The dataset and the feature cache, once for every run."""
    from benchmarks.policy_data import demos_from_episodes
    from policies.data import Vocab, all_texts
    from policies.features import FeatureTables, Featurizer

    task = create_task(preset.task)
    if task.presets:
        task.generate(preset.task_preset, data, progress=progress)
    # The same tables train_run builds (one per split), so every run's lookups are cache hits.
    splits = [demos_from_episodes(task.load(data, s).episodes(), task) for s in SHARED_SPLITS]
    vocab = Vocab.build(all_texts(splits[0]))
    seen = set()
    for variant in config.variants:
        cfg = make_config(variant, **preset.policy)
        key = (cfg.text, cfg.image, cfg.encoders, cfg.encoder_options, cfg.image_grid)
        if key not in seen:
            seen.add(key)
            featurizer = Featurizer(cfg, vocab)
            for demos in splits:
                FeatureTables(featurizer, demos, run.home() / "features", progress)


def _eval_file(config: AblationConfig, folder: Path) -> Path:
    return folder / "eval" / f"{config.split}-{config.questioner}.json"


def collect(config: AblationConfig, out: Path) -> dict[str, Any]:
    """results.json from what has finished: per run its metrics and every episode's outcome."""
    runs = []
    for variant in config.variants:
        for seed in config.seeds:
            path = _eval_file(config, run_dir(out, variant, seed))
            entry: dict[str, Any] = {"variant": variant, "seed": seed}
            if path.exists():
                result = json.loads(path.read_text())
                entry.update(summary=result["summary"], episodes=result["episodes"])
            runs.append(entry)
    results = {
        "format": 1,
        "config": config.to_dict(),
        "runs": runs,
        "versions": run.versions(),
        "git_commit": _git_commit(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
        },
    }
    atomic_write_json(out / "results.json", results)
    return results


def _claim(out: Path, config: AblationConfig, restart: bool) -> None:
    path = out / "ablate.json"
    mine = config.to_dict()
    if path.exists():
        theirs = json.loads(path.read_text())
        if theirs != mine:
            if not restart:
                diff = sorted(k for k in mine if mine[k] != theirs.get(k))
                raise AblationFolderError(
                    f"{out} holds an ablation of another config (differs in: "
                    f"{', '.join(diff)}); pass --restart to start over there, or another --out"
                )
            shutil.rmtree(out / "runs", ignore_errors=True)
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
