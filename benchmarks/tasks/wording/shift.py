"""How far each split's wording is from train's: unseen tokens and unseen sentences, measured.

Per split other than train: the share of its token occurrences whose token never occurs in a
train sentence, the share of its sentences with at least one such token, and the share of its
distinct sentences that are not train sentences. Words are lowercased letter runs (dialgrid's
`shift.words`: split on whitespace and punctuation); given `tokenize`, the same two token
figures are measured on its tokens too (a sentence model's subwords).

>>> stats = shift_stats({"train": ["grab the red ball"], "test": ["grab the ball", "take it"]})
>>> stats["test"]["unseen_word_tokens"]  # take, it: 2 of 5
0.4
>>> stats["test"]["sentences_with_unseen_word"], stats["test"]["new_sentences"]
(0.5, 1.0)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from benchmarks.tasks.shift import words


def shift_stats(
    source: str | Path | Mapping[str, Sequence[Any]],
    tokenize: Callable[[str], list[str]] | None = None,
) -> dict[str, dict[str, float]]:
    """The figures of every split but train, against train: `source` is a dataset folder or a
    mapping split -> sentences (strings or `Example`s) that has a "train"."""
    if isinstance(source, (str, Path)):
        from benchmarks.tasks.wording.examples import load_examples, split_names

        source = {s: load_examples(source, s) for s in split_names(source)}
    texts = {s: [getattr(e, "text", e) for e in examples] for s, examples in source.items()}
    if "train" not in texts:
        raise ValueError(f"shift_stats needs a 'train' split to compare with; got {list(texts)}")
    out = {}
    for split, sentences in texts.items():
        if split == "train":
            continue
        figures = {"examples": len(sentences), **_figures(texts["train"], sentences, words, "word")}
        distinct, seen = set(sentences), set(texts["train"])
        figures["new_sentences"] = len(distinct - seen) / len(distinct) if distinct else _NAN
        if tokenize is not None:
            figures |= _figures(texts["train"], sentences, tokenize, "subword")
        out[split] = figures
    return out


_NAN = float("nan")  # an empty split: no figure, never a 0 that would read as "no shift"


def _figures(train: Sequence[str], other: Sequence[str], tokenize, unit: str) -> dict:
    known = {token for text in train for token in tokenize(text)}
    tokens = [[token for token in tokenize(text)] for text in other]
    total = sum(map(len, tokens))
    unseen = [sum(token not in known for token in row) for row in tokens]
    return {
        f"unseen_{unit}_tokens": sum(unseen) / total if total else _NAN,
        f"sentences_with_unseen_{unit}": sum(n > 0 for n in unseen) / len(other) if other else _NAN,
    }


def format_shift(stats: Mapping[str, Mapping[str, float]]) -> str:
    """The figures as a few lines of text, one split per row.

    >>> print(format_shift({"test": {"examples": 2, "unseen_word_tokens": 0.4,
    ...     "sentences_with_unseen_word": 0.5, "new_sentences": 1.0}}))
    shift against train: unseen tokens (share of occurrences), sentences with one, new sentences
    split          examples  unseen words  with one  new sentences
    test                  2         0.400     0.500          1.000
    """
    subwords = any("unseen_subword_tokens" in s for s in stats.values())
    head = f"{'split':<13}  {'examples':>8}  {'unseen words':>12}  {'with one':>8}  new sentences"
    lines = [
        "shift against train: unseen tokens (share of occurrences), sentences with one, "
        "new sentences",
        head + ("  unseen subwords  with one" if subwords else ""),
    ]
    for split, s in stats.items():
        row = (
            f"{split:<13}  {s['examples']:>8}  {_cell(s['unseen_word_tokens']):>12}  "
            f"{_cell(s['sentences_with_unseen_word']):>8}  {_cell(s['new_sentences']):>13}"
        )
        if subwords:
            row += (
                f"  {_cell(s.get('unseen_subword_tokens', _NAN)):>15}  "
                f"{_cell(s.get('sentences_with_unseen_subword', _NAN)):>8}"
            )
        lines.append(row)
    return "\n".join(lines)


def _cell(value: float) -> str:
    return "n/a" if value != value else f"{value:.3f}"
