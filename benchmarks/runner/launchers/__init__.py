"""Where an ablation's runs execute: `local`, a fresh process per run on this machine (the
default), or `ray`, tasks on a Ray cluster (`benchmarks.runner.launchers.ray`, the `dialmat[ray]`
extra). Either way the run folders are the record: a run is done when its evaluation file
exists, a rerun skips it, and an interrupted run resumes from its checkpoints.

A launcher takes the runs still to do (`RunTask`), reports each one that finishes through a
callback, moves a bar of stages, and returns the runs that failed (`RunFailure`): the first
one, the others stopped, or with `keep_going` all of them once the rest have finished.

>>> task = RunTask("dialmat", 0, None, "/tmp/no-such-ablation/runs/dialmat-s0",
...                "pseudo_test", "learned")
>>> stages_done(task)  # nothing there yet: performer, Questioner and evaluation to do
0
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from benchmarks.infra.tracking import Tracking
from benchmarks.kinds import DEFAULT, get_kind


@dataclass(frozen=True)
class RunTask:
    """One run to launch: its arm and seed, its resolved config, its folder and its kind."""

    variant: str
    seed: int
    config: Any  # the kind's run config (a RunConfig for the embodied kind)
    folder: str
    split: str
    questioner: str
    device: str = "cpu"
    track: Tracking | None = None  # MLflow or TensorBoard as it trains (benchmarks.infra.tracking)
    kind: str = DEFAULT  # of benchmarks.kinds

    @property
    def eval_file(self) -> Path:
        return get_kind(self.kind).eval_file(self.folder, self.split, self.questioner)


@dataclass(frozen=True)
class RunFailure:
    """A run that did not finish: what happened, and the exception when there is one."""

    task: RunTask
    reason: str
    error: BaseException | None = None


Finished = Callable[[RunTask, float], None]  # a run and its seconds, as it finishes


class Launcher(Protocol):
    def describe(self, todo: int) -> str:
        """How `todo` runs will run ("2 at a time"), for the stage's header."""

    def check(self, device: str) -> None:
        """Before any work: can runs train on `device` where this launcher puts them?"""

    def close(self) -> None:
        """Let go of what `check` took (a cluster started for the command)."""

    def run(self, tasks: Sequence[RunTask], finished: Finished, bar: Any) -> list[RunFailure]:
        """Run `tasks`; `finished` for each as it ends well; the failures."""


def stages_done(task: RunTask) -> int:
    """How many of a run's stages (its kind's `stages`) its folder shows done: for the embodied
    kind the performer (`performer/done`), the Questioner (`questioner.pt`), the evaluation
    (its file). Read from the folder, so it works wherever the run runs, on a filesystem the
    driver shares."""
    marks = get_kind(task.kind).stage_marks(task.folder, task.split, task.questioner)
    return sum(mark.exists() for mark in marks)


def failed(exc: BaseException) -> str:
    """How a run whose code raised is reported, whichever launcher ran it."""
    return f"failed ({type(exc).__name__}: {exc})"


def show_stages(bar: Any, base: int, tasks: Sequence[RunTask]) -> None:
    """Move `bar` to the stages the folders of `tasks` show done, over `base` (those of the
    runs finished before)."""
    shown = base + sum(stages_done(t) for t in tasks)
    if shown > bar.n:
        bar.update(shown - bar.n)


def describe(failures: Sequence[RunFailure], out: Path) -> str:
    """One message for the runs that failed, each by arm and seed."""
    each = "; ".join(f"run {f.task.variant} seed {f.task.seed} {f.reason}" for f in failures)
    where = (
        f"its folder is {failures[0].task.folder}"
        if len(failures) == 1
        else f"their folders are under {out / 'runs'}"
    )
    return f"{each}; {where}. Finished runs are kept: the same command resumes"
