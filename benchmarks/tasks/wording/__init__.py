"""wording: classify an instruction's target object (18 labels) under a shift in wording.

A generated text-classification dataset for fine-tuning a sentence model: each sentence names
a target (colour x type, "red ball") and most also a distractor in another clause ("walk past
the blue box, then grab the red toy ball"). train, valid and test are worded in dialgrid's
seen forms; heldout_valid and heldout_test in held-out synonyms, clause orders and wrappers,
each from its own half of the held-out forms (`grammar.py`). The task has examples, not
trajectories: `examples(root, split)`, no environment.

>>> task = WordingTask()
>>> task.presets, len(LABELS), LABELS[:2]
(('standard', 'tiny'), 18, ('red ball', 'red box'))
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from benchmarks.tasks.base import TextTask
from benchmarks.tasks.hookspecs import hookimpl
from benchmarks.tasks.wording.config import HELDOUT_SPLITS, SPLITS, WordingConfig
from benchmarks.tasks.wording.examples import Example, WordingDataError, load_examples
from benchmarks.tasks.wording.grammar import LABELS
from benchmarks.tasks.wording.shift import format_shift, shift_stats

__all__ = [
    "HELDOUT_SPLITS",
    "LABELS",
    "SPLITS",
    "Example",
    "WordingConfig",
    "WordingDataError",
    "WordingTask",
    "format_shift",
    "load_examples",
    "shift_stats",
]


class WordingTask(TextTask):
    name = "wording"
    description = "instruction -> target object (18 labels), seen vs held-out wording (text)"
    presets = ("standard", "tiny")  # wording.config.PRESETS' names
    labels = LABELS
    splits = SPLITS

    def config(self, preset: str, **overrides: Any) -> WordingConfig:
        from benchmarks.tasks.wording.config import preset as make

        return make(preset, **overrides)

    def generate(
        self,
        preset: str,
        out: str | Path,
        progress: bool = True,
        overwrite: bool = False,
        verify: bool = False,
        jobs: int | None = None,
        **overrides: Any,
    ) -> dict:
        """Generate the preset's dataset in `out` (cached); returns the manifest. `progress`
        and `jobs` are accepted and ignored: it takes well under a second, in this process."""
        from benchmarks.tasks.wording.generate import generate

        return generate(self.config(preset, **overrides), out, preset, overwrite, verify)

    def examples(self, root: str | Path, split: str) -> list[Example]:
        return load_examples(root, split)

    def describe(self, out: str | Path, manifest: dict) -> str:
        """What `dialmat data` prints: the splits, any repaired file, and the shift."""
        splits, shift = manifest["splits"], manifest["shift"]  # keys sorted in the JSON
        lines = [
            f"{split:<13} {splits[split]['examples']:>5} examples, "
            f"{splits[split]['with_distractor']} with a distractor"
            for split in SPLITS
        ]
        lines += [
            f"repaired {rel} (it was {problem}): generated again, as recorded"
            for rel, problem in manifest.get("repaired", {}).items()
        ]
        lines.append(f"wrote {out}, its {len(splits)} files checked\n")
        return "\n".join(lines) + "\n" + format_shift({s: shift[s] for s in SPLITS if s in shift})


@hookimpl
def register_tasks(register):
    register("wording", WordingTask, description=WordingTask.description)
