"""Generate a wording dataset: deterministic in the seed, cached, repaired when damaged.

Layout of `OUT`: `dataset.json` (config, then the splits when complete) and one
`<split>.jsonl` per split (`examples.py`). The splits are drawn in SPLITS order from one random
stream per split, each sentence unique in the whole dataset (a repeat is drawn again), so the
same config gives the same bytes, and no sentence of one split is a sentence of another.
Generation takes well under a second, so a damaged file is repaired by drawing the whole
dataset again and rewriting only that file.

>>> import tempfile
>>> from benchmarks.tasks.wording.config import preset
>>> manifest = generate(preset("tiny"), tempfile.mkdtemp(), "tiny")
>>> manifest["complete"], manifest["splits"]["heldout_test"]["examples"]
(True, 32)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from benchmarks.infra.lock import LOCK_FILE, folder_lock
from benchmarks.tasks.dataset import MANIFEST, damaged_files
from benchmarks.tasks.dialgrid.language import Draw
from benchmarks.tasks.wording.config import PART, SPLITS, WordingConfig
from benchmarks.tasks.wording.examples import Example, example_line, split_file
from benchmarks.tasks.wording.grammar import LABELS, TYPES, part_forms, sentence
from benchmarks.tasks.wording.shift import shift_stats
from mat.shared.atomic import atomic_write_json, atomic_write_text, sha256_file
from policies.overrides import differences

FORMAT = 1  # bump when the files change meaning, so older datasets are refused
TRIES = 1000  # draws for one example before its split's wording is declared too small


class DatasetMismatchError(ValueError):
    """OUT holds a dataset of another config: refuse rather than mix the two."""


def draw_split(cfg: WordingConfig, split: str, taken: set[str]) -> tuple[list[Example], int]:
    """The split's examples, none of whose sentences is in `taken` (which gains them), and how
    many have a distractor clause. Labels are dealt round-robin and distractor clauses to
    round(distractor_rate * size) examples, then both shuffled: balanced, and exact."""
    rng = np.random.default_rng([cfg.seed, SPLITS.index(split)])
    part, size = PART[split], cfg.size(split)
    draw = Draw(rng, held_out=0.0 if part == "seen" else 1.0)  # a held-out half: every draw
    labels = rng.permutation(np.arange(size) % len(LABELS)).tolist()
    with_distractor = rng.permutation(np.arange(size) < round(cfg.distractor_rate * size))
    examples = []
    for i, (label, two) in enumerate(zip(labels, with_distractor.tolist())):
        for _ in range(TRIES):  # a repeat is drawn again, in the same shape
            other = _distractor(label, rng) if two else None
            text = sentence(label, other, part, draw, cfg.wrap_rate)
            if text not in taken:
                break
        else:
            raise ValueError(
                f"wording: could not draw {size} distinct {split} sentences (example {i} "
                f"repeated {TRIES} times): lower {split} or raise distractor_rate"
            )
        taken.add(text)
        examples.append(Example(f"{split}-{i:05d}", text, label))
    return examples, int(with_distractor.sum())


def _distractor(label: int, rng: np.random.Generator) -> int:
    """Another object: of the target's type, of its colour, or of neither, a third each, so
    that neither a colour word nor a noun alone tells the target."""
    colour, kind = divmod(label, len(TYPES))
    colours, kinds = len(LABELS) // len(TYPES), len(TYPES)
    # (same colour, same type): of the target's type, of its colour, of neither
    shares = ((False, True), (True, False), (False, False))[int(rng.integers(3))]
    candidates = [
        c * kinds + k
        for c in range(colours)
        for k in range(kinds)
        if (c == colour, k == kind) == shares
    ]
    return candidates[int(rng.integers(len(candidates)))]


def dataset(cfg: WordingConfig) -> tuple[dict[str, list[Example]], dict[str, int]]:
    """Every split's examples, and how many of each have a distractor."""
    taken: set[str] = set()
    drawn = {split: draw_split(cfg, split, taken) for split in SPLITS}
    return {s: d[0] for s, d in drawn.items()}, {s: d[1] for s, d in drawn.items()}


def generate(
    cfg: WordingConfig,
    out: str | Path,
    preset: str,
    overwrite: bool = False,
    verify: bool = False,
) -> dict:
    """Write the dataset of `cfg` (made from `preset`) to `out`; returns the manifest. A
    finished one of the same config is left as it is (nothing rewritten); with `verify`, its
    files are checked against the manifest first and each damaged one written again, listed
    under `"repaired"` (file -> what was wrong)."""
    out = Path(out)
    done = _finished(cfg, out)
    if done is not None and not (verify and _damaged(out, done)):
        return done
    with folder_lock(out):  # a second writer is refused; readers of a finished one never wait
        done = _finished(cfg, out)  # again, under the lock: a writer may have finished meanwhile
        if done is None:
            return _generate(cfg, out, preset, overwrite)
        damaged = _damaged(out, done) if verify else {}
        return {**done, "repaired": _repair(cfg, out, done, damaged)} if damaged else done


def _generate(cfg: WordingConfig, out: Path, preset: str, overwrite: bool) -> dict:
    header = _header(cfg, preset)
    _start(cfg, out, overwrite)
    atomic_write_json(out / MANIFEST, {**header, "complete": False})
    examples, distractors = dataset(cfg)
    splits = {}
    for split, rows in examples.items():
        path = _write(out, split, rows)
        splits[split] = {
            "examples": len(rows),
            "with_distractor": distractors[split],
            "bytes": path.stat().st_size,
            "sha256": sha256_file(path),
        }
    manifest = {
        **header,
        "complete": True,
        "labels": list(LABELS),
        "splits": splits,
        "held_out_forms": {s: part_forms(p) for s, p in PART.items() if p != "seen"},
        "shift": shift_stats(examples),
    }
    atomic_write_json(out / MANIFEST, manifest)
    return _read(out)  # as a later call reads it: JSON's lists, keys sorted


def _write(out: Path, split: str, rows: list[Example]) -> Path:
    return atomic_write_text(split_file(out, split), "".join(example_line(e) + "\n" for e in rows))


def _repair(cfg: WordingConfig, out: Path, manifest: dict, damaged: dict) -> dict[str, str]:
    examples, _ = dataset(cfg)
    for rel in damaged:
        _write(out, rel.removesuffix(".jsonl"), examples[rel.removesuffix(".jsonl")])
    still = _damaged(out, manifest)
    if still:
        rel, problem = next(iter(still.items()))
        raise DatasetMismatchError(
            f"{out / rel}: written again, it is still {problem}: this dialmat makes other data "
            "than the one that made the dataset; replace it with dialmat data --restart"
        )
    return damaged


def _damaged(out: Path, manifest: dict) -> dict[str, str]:
    """Split file -> what is wrong with it (missing, size, checksum), against the manifest."""
    files = {split_file(".", s).name: record for s, record in manifest["splits"].items()}
    return damaged_files(out, {"files": files})


def _header(cfg: WordingConfig, preset: str) -> dict:
    return {"task": "wording", "format": FORMAT, "preset": preset, "config": cfg.to_dict()}


def _read(out: Path) -> dict | None:
    try:
        return json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return None


def _finished(cfg: WordingConfig, out: Path) -> dict | None:
    """The manifest of a finished dataset of exactly this config, else None."""
    old = _read(out)
    return old if old is not None and not _mismatch(old, cfg) and old.get("complete") else None


def _mismatch(old: dict, cfg: WordingConfig) -> list[str]:
    """What makes a manifest another dataset than `cfg`'s: its task, format, config fields.
    Configs compare as configs, so a field added since at its default changes nothing."""
    if old.get("task") != "wording":
        return [f"task {old.get('task')!r}"]
    if old.get("format") != FORMAT:
        return [f"format {old.get('format')} (this dialmat writes {FORMAT})"]
    try:
        there = WordingConfig(**(old.get("config") or {}))
    except (TypeError, ValueError):
        return ["config (not a wording config)"]
    asked = cfg.to_dict()
    return [
        f"{k}: {there.to_dict()[k]} there, {asked[k]} asked"
        for k in differences(there.to_dict(), asked)
    ]


def _start(cfg: WordingConfig, out: Path, overwrite: bool) -> None:
    old = _read(out)
    if old is not None:
        mismatch = _mismatch(old, cfg)
        if mismatch and not overwrite:
            raise DatasetMismatchError(
                f"{out} holds a dataset of another config ({'; '.join(mismatch)}); replace it "
                "with dialmat data --restart (overwrite=True), or choose another folder"
            )
        for split in SPLITS:
            split_file(out, split).unlink(missing_ok=True)
    elif any(p.name != LOCK_FILE for p in out.iterdir()) and not overwrite:  # ours: the lock
        raise DatasetMismatchError(
            f"{out} is not empty and holds no {MANIFEST}; choose another folder"
        )
