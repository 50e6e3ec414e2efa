"""How far a dataset's unseen split is from its training split: words and pixels, measured.

Per split, from the files alone:
- the share of the split's instruction tokens (occurrences) whose word never occurs in a
  train instruction, and the same for the oracle's answers;
- the total-variation distance between the splits' joint colour histograms (8 levels per RGB
  channel, 512 colours, over every pixel of every frame) and train's: 0 for the same colour mix,
  1 when no colour of one occurs in the other;
- where the data record their draws (dialgrid's grammar and looks), the share of wording draws
  (the episodes' instructions and their trajectories' speakers) that came from a held-out form,
  and the share of trajectories shown in a held-out floor tint or colour cast.
An empty split, or data that do not record draws, gives NaN (printed "n/a"), never a 0 that
would read as "no shift".

>>> unseen_share(["go to the ball"], ["go to the red ball", "grab it"])  # red, grab, it: 3 of 7
0.42857142857142855
>>> import numpy as np
>>> black, red = np.zeros((1, 2, 2, 3), np.uint8), np.zeros((1, 2, 2, 3), np.uint8)
>>> red[..., 0] = 255
>>> histogram_distance(colour_histogram([black]), colour_histogram([red]))
1.0
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

WORD = re.compile(r"[a-z]+")
LEVELS = 8  # per channel: 256 / 8 = 32 values each, so small rendering noise stays in a bin


def words(text: str) -> list[str]:
    """Lowercase letter runs: the unit the token shares count."""
    return WORD.findall(text.lower())


def unseen_share(train: Iterable[str], other: Iterable[str]) -> float:
    """Share of `other`'s word occurrences whose word never occurs in `train`."""
    known = {w for text in train for w in words(text)}
    tokens = [w for text in other for w in words(text)]
    return sum(w not in known for w in tokens) / len(tokens) if tokens else float("nan")


def colour_histogram(frames: Iterable[np.ndarray]) -> np.ndarray:
    """(LEVELS**3,) normalised histogram of the colours of every pixel of uint8 RGB frames."""
    counts = np.zeros(LEVELS**3, np.int64)
    for block in frames:
        block = np.asarray(block)
        if block.dtype != np.uint8 or block.shape[-1] != 3:
            raise ValueError(f"frames must be uint8 (..., 3), got {block.dtype} {block.shape}")
        level = (block.reshape(-1, 3).astype(np.int64) * LEVELS) >> 8  # 0..LEVELS-1
        index = (level[:, 0] * LEVELS + level[:, 1]) * LEVELS + level[:, 2]
        counts += np.bincount(index, minlength=LEVELS**3)
    total = counts.sum()
    return counts / total if total else np.full(LEVELS**3, np.nan)


def histogram_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Total variation between two normalised histograms: half the L1 distance."""
    return float(0.5 * np.abs(a - b).sum())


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
            **held_out_shares(loaded[split]),
        }
    return out


def held_out_shares(result: Any) -> dict[str, float]:
    """Held-out wording draws over all wording draws, and trajectories in a held-out look."""
    held = drawn = looks = held_looks = 0
    for traj in result.trajectories:
        scene, used = traj.scene, {e.index for e in traj.episodes()}
        groups = [g for k, g in enumerate(scene.get("instruction_forms", ())) if k in used]
        if "speaker_forms" in scene:
            groups.append(scene["speaker_forms"])
        held += sum(len(g["held_out"]) for g in groups)
        drawn += sum(g["drawn"] for g in groups)
        if "look_forms" in scene:
            looks += 1
            held_looks += bool(scene["look_forms"]["held_out"])
    nan = float("nan")
    return {
        "held_out_forms": held / drawn if drawn else nan,
        "held_out_looks": held_looks / looks if looks else nan,
    }


def _texts(result: Any) -> tuple[list[str], list[str]]:
    episodes = result.episodes()
    instructions = [e.subgoal.instruction for e in episodes]
    answers = [a.text for e in episodes for a in e.subgoal.answers]
    return instructions, answers


def format_stats(stats: dict[str, dict]) -> str:
    """The shift as a table, one split per row."""
    lines = [
        "shift against train: unseen words (share of token occurrences), colour distance, and the"
        " share of wording draws and of looks that were held out",
        "",
        "| split | episodes | unseen instruction tokens | unseen answer tokens | colour TV "
        "| held-out forms | held-out looks |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for split, s in stats.items():
        lines.append(
            f"| {split} | {s['episodes']} | {_cell(s['unseen_instruction_tokens'], 3)} | "
            f"{_cell(s['unseen_answer_tokens'], 3)} | {_cell(s['colour_distance'], 4)} | "
            f"{_cell(s.get('held_out_forms', float('nan')), 3)} | "
            f"{_cell(s.get('held_out_looks', float('nan')), 3)} |"
        )
    return "\n".join(lines)


def _cell(value: float, digits: int) -> str:
    return "n/a" if value != value else f"{value:.{digits}f}"  # NaN: an empty split
