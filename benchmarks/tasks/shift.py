"""How far a dataset's unseen split is from its training split: words and pixels, measured.

Three numbers per split against train, from the files alone:
- the share of the split's instruction tokens (occurrences) whose word never occurs in a
  train instruction, and the same for the oracle's answers;
- the total-variation distance between the splits' colour histograms (16 bins per RGB
  channel over every frame, averaged over the channels): 0 for the same colours, 1 for
  disjoint ones.

>>> unseen_share(["go to the ball"], ["go to the red ball", "grab it"])  # red, grab, it: 3 of 7
0.42857142857142855
>>> import numpy as np
>>> black, white = np.zeros((1, 2, 2, 3), np.uint8), np.full((1, 2, 2, 3), 255, np.uint8)
>>> histogram_distance(colour_histogram([black]), colour_histogram([white]))
1.0
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

WORD = re.compile(r"[a-z]+")
BINS = 16


def words(text: str) -> list[str]:
    """Lowercase letter runs: the unit the token shares count."""
    return WORD.findall(text.lower())


def unseen_share(train: Iterable[str], other: Iterable[str]) -> float:
    """Share of `other`'s word occurrences whose word never occurs in `train`."""
    known = {w for text in train for w in words(text)}
    tokens = [w for text in other for w in words(text)]
    return sum(w not in known for w in tokens) / len(tokens) if tokens else 0.0


def colour_histogram(frames: Iterable[np.ndarray]) -> np.ndarray:
    """(3, BINS) normalised histogram of the RGB values of every frame given."""
    counts = np.zeros((3, BINS), np.int64)
    for block in frames:
        pixels = np.asarray(block).reshape(-1, 3) // (256 // BINS)
        for c in range(3):
            counts[c] += np.bincount(pixels[:, c], minlength=BINS)
    return counts / np.maximum(counts.sum(1, keepdims=True), 1)


def histogram_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Total variation between two (3, BINS) histograms, averaged over the channels."""
    return float(0.5 * np.abs(a - b).sum(1).mean())


def shift_stats(task: Any, root: str | Path, splits: Sequence[str]) -> dict[str, dict]:
    """Per split in `splits` (train first is added if missing): its episodes' instructions and
    answers against train's, and its frames' colours against train's."""
    loaded = {s: task.load(root, s) for s in dict.fromkeys(["train", *splits])}
    texts = {s: _texts(r) for s, r in loaded.items()}
    hists = {s: colour_histogram(t.frames() for t in r.trajectories) for s, r in loaded.items()}
    out = {}
    for split in splits:
        out[split] = {
            "episodes": len(texts[split][0]),
            "unseen_instruction_tokens": unseen_share(texts["train"][0], texts[split][0]),
            "unseen_answer_tokens": unseen_share(texts["train"][1], texts[split][1]),
            "colour_distance": histogram_distance(hists["train"], hists[split]),
        }
    return out


def _texts(result: Any) -> tuple[list[str], list[str]]:
    episodes = result.episodes()
    instructions = [e.subgoal.instruction for e in episodes]
    answers = [a.text for e in episodes for a in e.subgoal.answers]
    return instructions, answers


def format_stats(stats: dict[str, dict]) -> str:
    """The shift as a table, one split per row."""
    lines = [
        "shift against train: unseen words (share of token occurrences) and colour distance",
        "",
        "| split | episodes | unseen instruction tokens | unseen answer tokens | colour TV |",
        "| --- | --- | --- | --- | --- |",
    ]
    for split, s in stats.items():
        lines.append(
            f"| {split} | {s['episodes']} | {s['unseen_instruction_tokens']:.3f} | "
            f"{s['unseen_answer_tokens']:.3f} | {s['colour_distance']:.4f} |"
        )
    return "\n".join(lines)
