"""What the policy learns from: `Demo`s (one subgoal episode each), and their words.

The benchmarks turn a task's episodes into `Demo`s; this package never sees a task, so any
source of demonstrations (the built-in task, DialFRED, a user's own) trains the same way.

>>> import numpy as np
>>> demo = Demo("t0:0", "go to the ball", (qa_statement("appearance", "ball", "The ball is red."),),
...             np.zeros((2, 8, 8, 3), np.uint8), (2, 0), (-1, -1))
>>> demo.answers[0]
'what does the ball look like? The ball is red.'
>>> Vocab.build(["go to the ball"]).encode("go to the box")
[3, 5, 4, 1]
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

QUESTION_TYPES = ("location", "appearance", "direction")  # DialFRED's three, in its order
CHOICES = ("none", *QUESTION_TYPES)  # what the Questioner chooses among
QUESTIONS = {  # DialFRED's question templates, in words
    "location": "where is the {noun}?",
    "appearance": "what does the {noun} look like?",
    "direction": "which direction should I go?",
}


def qa_statement(qtype: str, noun: str | None, answer: str) -> str:
    """One (question, answer) pair of the dialogue D, as one string the encoders read.

    Args:
        qtype: the question type: "location", "appearance" or "direction".
        noun: the object asked about; None for direction.
        answer: the oracle's answer.
    """
    if qtype not in QUESTIONS:
        raise ValueError(f"unknown question type {qtype!r}; valid: {', '.join(QUESTION_TYPES)}")
    return f"{QUESTIONS[qtype].format(noun=noun)} {answer}"


@dataclass(frozen=True)
class Demo:
    """One expert subgoal episode.

    `frames[t]` is what the agent saw before the expert's `actions[t]`; `objects[t]` is the
    object class index of an interaction, -1 for none. `answers` are the QA statements the
    oracle gave at the subgoal's start, any subset of which training shows the performer.
    `question` is the necessary-question label for the Questioner's pretraining: an index into
    `CHOICES` (0 = none) and an object index (-1 for none or direction).
    """

    key: str
    instruction: str
    answers: tuple[str, ...]
    frames: np.ndarray  # uint8 (T, H, W, 3)
    actions: tuple[int, ...]
    objects: tuple[int, ...]
    question: tuple[int, int] = (0, -1)

    def __post_init__(self) -> None:
        t = len(self.actions)
        if t == 0 or len(self.objects) != t or len(self.frames) != t:
            raise ValueError(
                f"demo {self.key!r}: needs T >= 1 actions with one object and one frame each; "
                f"got {t} actions, {len(self.objects)} objects, {len(self.frames)} frames"
            )


_WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")


def words(text: str) -> list[str]:
    """Lower-cased words and punctuation marks."""
    return _WORD.findall(text.lower())


@dataclass(frozen=True)
class Vocab:
    """Word -> index for the trainable word embeddings; 0 pads, 1 is unknown."""

    words: tuple[str, ...]

    @classmethod
    def build(cls, texts: Iterable[str]) -> Vocab:
        """The vocabulary of every word in `texts`, sorted, after the pad and unknown entries.

        Args:
            texts: the strings whose words are indexed.
        """
        seen = sorted({w for text in texts for w in words(text)})
        return cls(("<pad>", "<unk>", *seen))

    def __len__(self) -> int:
        return len(self.words)

    def encode(self, text: str) -> list[int]:
        """The word indices of `text`; 1 for an unknown word, and `[1]` for no words.

        Args:
            text: the string to index, lower-cased and split into words.
        """
        index = self._index
        return [index.get(w, 1) for w in words(text)] or [1]

    @property
    def _index(self) -> dict[str, int]:
        cached = self.__dict__.get("_index_cache")
        if cached is None:
            cached = {w: i for i, w in enumerate(self.words)}
            object.__setattr__(self, "_index_cache", cached)
        return cached


def cap_demos(demos: Sequence[Demo], limit: int) -> list[Demo]:
    """At most `limit` of `demos`, the same ones for every run whatever its seed (a fixed shuffle
    of the demos, independent of their order, cut at `limit`), kept in their order; 0 keeps all.

    A smaller training set is what opens a gap between fit and generalisation, and arms compared
    on the same seeds should also train on the same demos.

    >>> frame = np.zeros((1, 1, 1, 3), np.uint8)
    >>> d = [Demo(str(i), "go", (), frame, (0,), (-1,)) for i in range(5)]
    >>> [x.key for x in cap_demos(d, 3)] == [x.key for x in cap_demos(list(reversed(d)), 3)][::-1]
    True
    """
    if limit < 0:
        raise ValueError(f"a demo cap must be >= 0 (0: no cap), got {limit}")
    if not limit or limit >= len(demos):
        return list(demos)
    # rank by a hash of the key, so the choice does not depend on how the demos were listed
    ranked = sorted(range(len(demos)), key=lambda i: (_stable_hash(demos[i].key), demos[i].key))
    chosen = set(ranked[:limit])
    return [d for i, d in enumerate(demos) if i in chosen]


def _stable_hash(text: str) -> int:
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "big")


def all_texts(demos: Sequence[Demo]) -> list[str]:
    """Every distinct instruction and QA statement, in a stable order."""
    return sorted({d.instruction for d in demos} | {a for d in demos for a in d.answers})
