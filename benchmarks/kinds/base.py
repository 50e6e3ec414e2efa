"""What a kind of run is to the ablation runner: its arms, one run, and that run's outcomes.

The runner (`benchmarks.runner.ablate`) is the same for every kind: the launchers, resume, locks,
Ctrl-C, tracking, `results.json`, the paired bootstrap, tables, plots and pages. A kind says
only what differs: how a (preset, arm, seed) becomes a config, what is checked and prepared
once before the runs, how one run trains and evaluates into its folder, and what an evaluation
file holds. That file has a `summary` and per-unit outcomes, which are what pairing pairs
within a seed: `episodes` (the embodied kind's, `benchmarks.stats.metrics.EpisodeOutcome`s) or
`units` (any kind's: per metric, the units' keys and values), and optionally `robust`, the
per-unit robust accuracy block `benchmarks.stats.metrics.demo_values` reads.

A plugin adds a kind through the `register_kinds` hook (entry-point group `dialmat.kinds`)
and runs it from a preset registered with `kind="<name>"`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

Runs = Mapping[tuple[str, int], Any]  # (arm, seed) -> that run's resolved config


class RunKind(ABC):
    """One kind of run. Subclasses set the class attributes and implement the methods.

    `unit` names what a comparison pairs within a seed ("episode", "example"); `stages` the
    run's stages that `stages_done` counts (the progress bar's); `default_split` where an
    ablation evaluates unless told; `metrics` the per-unit metrics of the arms' table, paired
    between arms (robust accuracy, when measured, has tables of its own); `robust_caption` how
    the robust table describes what was attacked ({split} and {steps} filled in).
    """

    name: str
    unit: str = "episode"
    stages: tuple[str, ...] = ("train", "eval")
    default_split: str = "test"
    metrics: tuple[str, ...] = ()
    references: tuple[str, ...] = ()  # what an ablation compares with when its preset says not
    robust_caption: str = ""
    robust_unit: str = "demo"  # what robust accuracy pairs within a seed
    robust_axis: str = "accuracy"  # the robust plot's y axis
    attacked: str = "the input embeddings"  # where the robust attack perturbs, in words
    run_format: int = 1  # the version of the kind's run.json, which evaluation files record

    @property
    @abstractmethod
    def config_class(self) -> type:
        """The frozen dataclass of one run's config; a preset's overrides are checked on it."""

    @abstractmethod
    def resolve(
        self, preset: str, arm: str, seed: int, overrides: Mapping[str, Any] | None = None
    ) -> Any:
        """One run's config from the preset's table, the arm's and `overrides`."""

    @abstractmethod
    def check(self, runs: Runs, split: str, questioner: str) -> None:
        """Every name and value of the ablation's runs, before any work or write."""

    @abstractmethod
    def prepare(self, runs: Runs, split: str, progress: bool) -> None:
        """What every run reads, made once before the runs (data, caches), with its stages."""

    @abstractmethod
    def eval_file(self, folder: str | Path, split: str, questioner: str) -> Path:
        """Where a run's evaluation on `split` lives: the run is done when it exists."""

    @abstractmethod
    def run(self, task: Any, tracker: Any = None) -> dict[str, Any]:
        """Train (resuming) and evaluate one `benchmarks.runner.launchers.RunTask` in its folder, in
        this process; returns the evaluation file's contents."""

    def stage_marks(self, folder: str | Path, split: str, questioner: str) -> list[Path]:
        """The files whose presence says each of `stages` is done (the last: `eval_file`)."""
        return [self.eval_file(folder, split, questioner)]

    def done(self, folder: Path, config: Any, split: str, questioner: str) -> bool:
        """Whether the run in `folder` is finished (its evaluation file is there)."""
        return self.eval_file(folder, split, questioner).exists()

    def first(self, config: Any) -> bool:
        """Whether the run goes first (the longest, so that the last runs are short)."""
        return False

    def arm_rows(self, names: Sequence[str]) -> list[dict[str, Any]]:
        """Each arm's name, label and paper numbers (None), in `names`' order."""
        return [{"name": n, "label": n, "paper": None} for n in names]

    def run_line(self, summary: Mapping[str, Any]) -> str:
        """A finished run's headline numbers, for its line on the console."""
        return "  ".join(f"{m} {summary[m]:.3f}" for m in self.metrics if m in summary)
