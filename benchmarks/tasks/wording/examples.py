"""wording's examples and their files: one JSON line per example, `ROOT/<split>.jsonl`.

`dataset.json` records each split file's size and sha256; `load_examples` checks them, so a
damaged file is an error that names it and says how to make it again, never silent data.

>>> line = example_line(Example("train-00000", "grab the red ball", 0))
>>> line
'{"key": "train-00000", "label": 0, "text": "grab the red ball"}'
>>> parse_line(line, "train.jsonl", 1) == Example("train-00000", "grab the red ball", 0)
True
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from benchmarks.tasks.dataset import MANIFEST
from benchmarks.tasks.wording.config import SPLITS
from benchmarks.tasks.wording.grammar import LABELS
from mat.shared.atomic import sha256_file


@dataclass(frozen=True)
class Example:
    key: str  # "<split>-<index>", unique in the dataset
    text: str
    label: int  # an index into LABELS


class WordingDataError(ValueError):
    """A wording dataset folder, split or file that cannot be read as written."""


def split_file(root: str | Path, split: str) -> Path:
    return Path(root) / f"{split}.jsonl"


def example_line(example: Example) -> str:
    return json.dumps(
        {"key": example.key, "label": example.label, "text": example.text}, sort_keys=True
    )


def parse_line(line: str, where: str | Path, number: int) -> Example:
    """One line of a split file as an Example; a `WordingDataError` naming the file and line."""
    try:
        row = json.loads(line)
        example = Example(str(row["key"]), str(row["text"]), row["label"])
    except (ValueError, KeyError, TypeError) as exc:
        raise WordingDataError(f"{where}:{number}: not an example line ({exc!r})") from None
    if not isinstance(example.label, int) or not 0 <= example.label < len(LABELS):
        raise WordingDataError(
            f"{where}:{number}: label {example.label!r} is not in 0..{len(LABELS) - 1}"
        )
    return example


def finished_manifest(root: str | Path) -> dict:
    """The manifest of a finished wording dataset in `root`, or a `WordingDataError` saying why
    there is none and how to make one."""
    root = Path(root)
    path = root / MANIFEST
    make = f"generate it with `dialmat data --task wording --preset standard --out {root}`"
    if not root.is_dir():
        raise WordingDataError(f"{root}: no such dataset folder; {make}")
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise WordingDataError(f"{root}: no {MANIFEST}, so no wording dataset; {make}") from None
    except ValueError as exc:
        raise WordingDataError(f"{path}: not valid JSON ({exc}); {make}") from None
    if manifest.get("task") != "wording":
        raise WordingDataError(f"{root} holds a {manifest.get('task')!r} dataset, not wording's")
    if not manifest.get("complete"):
        raise WordingDataError(
            f"{root}: its generation did not finish; run the same `dialmat data` command again"
        )
    return manifest


def split_names(root: str | Path) -> list[str]:
    """The splits a finished dataset in `root` holds, in SPLITS order (its JSON sorts keys)."""
    return [split for split in SPLITS if split in finished_manifest(root)["splits"]]


def load_examples(root: str | Path, split: str) -> list[Example]:
    """Every example of `split` in the dataset folder `root`, its file checked against the
    manifest's checksum first.

    >>> import tempfile
    >>> try:
    ...     load_examples(tempfile.mkdtemp(), "unseen")
    ... except WordingDataError as exc:
    ...     print(str(exc).split(";")[0])
    unknown split 'unseen' of wording
    """
    if split not in SPLITS:
        raise WordingDataError(f"unknown split {split!r} of wording; valid: {', '.join(SPLITS)}")
    root = Path(root)
    manifest = finished_manifest(root)
    record = manifest["splits"].get(split)
    path = split_file(root, split)
    fix = f"regenerate it with `{regenerate_command(root, manifest)}` (it repairs damaged files)"
    if record is None:
        valid = ", ".join(manifest["splits"])
        raise WordingDataError(f"{root} has no split {split!r}; valid: {valid}")
    if not path.is_file():
        raise WordingDataError(f"{path}: missing; {fix}")
    if path.stat().st_size != record["bytes"] or sha256_file(path) != record["sha256"]:
        raise WordingDataError(f"{path}: damaged (not the file {MANIFEST} records); {fix}")
    lines = path.read_text().splitlines()
    return [parse_line(line, path, i) for i, line in enumerate(lines, 1)]


def regenerate_command(root: str | Path, manifest: dict) -> str:
    """The `dialmat data` command that makes the dataset of `manifest` again: its preset and a
    --set for each config field that differs from the preset's."""
    from benchmarks.tasks.wording.config import PRESETS, preset

    name = manifest.get("preset")
    name = name if name in PRESETS else "standard"
    base = preset(name).to_dict()
    sets = [
        f" --set {k}={json.dumps(v)}"
        for k, v in sorted(manifest.get("config", {}).items())
        if base.get(k) != v
    ]
    return f"dialmat data --task wording --preset {name} --out {root}" + "".join(sets)
