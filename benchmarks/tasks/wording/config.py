"""wording's configuration: split sizes, rates and the seed; presets are tables of overrides.

>>> cfg = preset("tiny", seed=3)
>>> cfg.train, cfg.heldout_test, cfg.seed
(64, 32, 3)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from policies.overrides import apply

SPLITS = ("train", "valid", "test", "heldout_valid", "heldout_test")
HELDOUT_SPLITS = ("heldout_valid", "heldout_test")
PART = {  # the grammar part each split draws from (grammar.PARTS)
    "train": "seen",
    "valid": "seen",
    "test": "seen",
    "heldout_valid": "A",
    "heldout_test": "B",
}


@dataclass(frozen=True)
class WordingConfig:
    seed: int = 0  # another seed, another dataset (every split's draws start from it)
    train: int = 2000  # examples per split; labels as even as the size allows (18 labels)
    valid: int = 300
    test: int = 400
    heldout_valid: int = 400
    heldout_test: int = 400
    distractor_rate: float = 0.8  # sentences with a distractor clause: the label then needs
    # reading which clause holds the target; the rest name the target alone
    wrap_rate: float = 0.25  # each of the politeness and filler wrappers, as dialgrid's noise

    def __post_init__(self) -> None:
        for split in SPLITS:
            if getattr(self, split) < 1:
                raise ValueError(f"{split} must be >= 1 example, got {getattr(self, split)}")
        for name in ("distractor_rate", "wrap_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    def size(self, split: str) -> int:
        return getattr(self, split)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


PRESETS: dict[str, dict[str, Any]] = {
    "standard": {},  # the benchmark's sizes: 2,000 to train on, 400 per test split
    "tiny": dict(train=64, valid=32, test=32, heldout_valid=32, heldout_test=32),  # for tests
}


def preset(name: str, **overrides: Any) -> WordingConfig:
    """The preset's config with `overrides` applied (fields of WordingConfig, typed and checked
    by name as dialgrid's are)."""
    if name not in PRESETS:
        raise ValueError(f"unknown wording preset {name!r}; valid: {', '.join(PRESETS)}")
    return apply(WordingConfig(**PRESETS[name]), overrides, "wording")
