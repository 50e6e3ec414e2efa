"""The text kind: fine-tune a pretrained language model through the Hugging Face Trainer, one
arm (plain fine-tuning, or a method through `AdversarialHFTrainer`) x seed a run, and measure
it on a shift in wording.

Its data is the `wording` task's (`benchmarks.tasks.wording`): instructions from dialgrid's
grammar, labelled with the target's colour x type; train, valid and test in the seen
wordings, heldout_valid (for every choice) and heldout_test (read once) in wordings training
never saw. Its units are examples: each run records, per example, clean correctness on the
evaluated split and on the seen test, and robust correctness under L2 PGD on the input
embeddings at each radius, so that arms pair example by example within a seed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from benchmarks.kinds.base import RunKind, Runs
from benchmarks.kinds.hookspecs import hookimpl


class TextKind(RunKind):
    name = "text"
    unit = "example"
    stages = ("train", "eval")
    default_split = "heldout_test"
    metrics = ("heldout_acc", "seen_acc")
    references = ("plain", "random")
    robust_caption = (
        "robust accuracy on {split}: an example counts when its prediction is right at the "
        "clean point and at every iterate of the attack, mean over examples and seeds [95% "
        "two-level bootstrap CI]; L2 PGD, {steps} steps, on the input embeddings, radius a "
        "fraction of each example's clean embedding norm r"
    )
    robust_unit = "example"
    robust_axis = "accuracy (robust: right at every iterate)"
    attacked = "the input embeddings"

    @property
    def config_class(self) -> type:
        from benchmarks.kinds.text.config import TextRunConfig

        return TextRunConfig

    def resolve(self, preset, arm, seed, overrides=None):
        from benchmarks.kinds.text.config import resolve

        return resolve(preset, arm, seed, overrides)

    def check(self, runs: Runs, split: str, questioner: str) -> None:
        from benchmarks.kinds.text.run import text_task

        if questioner != "learned":
            raise ValueError(f"--questioner {questioner}: the text kind has no Questioner")
        first = next(iter(runs.values()))
        task = text_task(first)  # an unknown task, or one without examples, fails here
        valid = [s for s in task.splits if s != "train"]
        if split not in valid:
            why = " (choose on heldout_valid; heldout_test is read once)"
            raise ValueError(
                f"--split {split!r}: a text ablation evaluates on one of {', '.join(valid)}"
                + (why if "heldout_valid" in valid else "")
            )
        if first.eval.seen_split not in valid:
            raise ValueError(
                f"eval.seen_split {first.eval.seen_split!r}: not a split of task "
                f"{task.name!r} but train; valid: {', '.join(valid)}"
            )
        if first.model.pretrained:
            from encoders.minilm import packaged_folder

            packaged_folder()  # the weights' extra, or an error naming it, before any work
        _check_data(first)

    def prepare(self, runs: Runs, split: str, progress: bool) -> None:
        from benchmarks.infra.console import stage
        from benchmarks.tasks import create_task

        first = next(iter(runs.values()))
        with stage("data", f"{first.task.name} {first.task.preset} in {first.data}", progress):
            if _generates(first):
                create_task(first.task.name).generate(
                    first.task.preset, first.data, progress=progress
                )

    @property
    def run_format(self) -> int:
        from benchmarks.kinds.text.run import FORMAT

        return FORMAT

    def eval_file(self, folder, split, questioner) -> Path:
        from benchmarks.kinds.text.run import eval_file

        return eval_file(folder, split)

    def stage_marks(self, folder, split, questioner) -> list[Path]:
        from benchmarks.kinds.text.run import TRAINED

        return [Path(folder) / TRAINED, self.eval_file(folder, split, questioner)]

    def done(self, folder, config, split, questioner) -> bool:
        return self.eval_file(folder, split, questioner).exists()

    def first(self, config) -> bool:
        return bool(config.method.name)  # a method's extra passes: the longest runs

    def run(self, task, tracker=None) -> dict[str, Any]:
        from benchmarks.kinds.text.run import evaluate, logged_steps, train

        if not self.done(Path(task.folder), task.config, task.split, task.questioner):
            train(task.config, task.folder, device=task.device)
        if tracker:
            tracker.epochs(logged_steps(task.folder))  # the Trainer's log, once
        return evaluate(task.config, task.folder, task.split, device=task.device)

    def arm_rows(self, names: Sequence[str]) -> list[dict[str, Any]]:
        from benchmarks.kinds.text.config import ARMS, LABELS

        order = [n for n in ARMS if n in names] + [n for n in names if n not in ARMS]
        return [{"name": n, "label": LABELS.get(n, n), "paper": None} for n in order]

    def run_line(self, summary: Mapping[str, Any]) -> str:
        return f"held-out {summary['heldout_acc']:.3f}  seen {summary['seen_acc']:.3f}"


def _generates(config) -> bool:
    """Whether the run's data is its task preset's, in the default folder, made when missing
    (a folder named with data= is the user's, read as it is)."""
    from benchmarks.config import default_data
    from benchmarks.tasks import create_task

    task = create_task(config.task.name)
    return bool(task.presets) and Path(config.data) == default_data(config.task)


def _check_data(config) -> None:
    """The run's data: the preset's own folder is generated when missing; a folder the user
    named must hold the task's finished data."""
    if _generates(config):
        return
    from benchmarks.tasks.dataset import read_manifest

    data = Path(config.data)
    manifest = read_manifest(data) if data.is_dir() else None
    if manifest is None or not manifest.get("complete"):
        raise ValueError(
            f"data {data} is not a finished dataset of task {config.task.name!r}: make one with "
            f"dialmat data --task {config.task.name} --out {data}, or leave data unset to use "
            "the preset's"
        )


@hookimpl
def register_kinds(register):
    register(
        "text",
        TextKind(),
        description="a pretrained language model fine-tuned through the Hugging Face Trainer, "
        "evaluated per example on a shift in wording",
    )
