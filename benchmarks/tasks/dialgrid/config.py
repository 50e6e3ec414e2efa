"""dialgrid's configuration: levels, splits and presets (named tables of overrides).

Seen configurations make up train and valid_seen (new seeds); valid_unseen uses held-out
configurations (other room sizes and distractor counts) and its own seeds, and is halved into
pseudo_valid and pseudo_test by layout. Seeds start at different bases per split, and the
generator also drops any seed whose layout already occurred anywhere in the dataset.

Language and looks shift too (`language.py`, `look.py`): each split has a `held_out` rate, the
chance that a wording or appearance draw comes from the held-out forms; 0 for train and
valid_seen, `UNSEEN_HELD_OUT` for valid_unseen. `language="template"` and `looks="plain"` give
the single-template, as-rendered data of the first dialgrid (no draws, the same files).

>>> cfg = preset("quick")
>>> [s.name for s in cfg.splits], cfg.frame_size
(['train', 'valid_seen', 'valid_unseen'], 56)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from benchmarks.tasks.dialgrid.world import Level
from policies.overrides import apply


def _single_room(name: str, room_size: int, dists: int, actions: tuple, instrs: tuple) -> Level:
    """minigrid's LevelGen confined to one room: no doors, locks or location words."""
    kwargs = dict(
        room_size=room_size,
        num_rows=1,
        num_cols=1,
        num_dists=dists,
        locked_room_prob=0.0,
        locations=False,
        unblocking=False,
        implicit_unlock=False,
        action_kinds=actions,
        instr_kinds=instrs,
    )
    return Level(name, None, tuple(kwargs.items()))


LEVELS = {
    level.name: level
    for level in (
        # quick, seen
        Level("GoToLocal", "BabyAI-GoToLocal-v0"),
        Level("PickupLoc", "BabyAI-PickupLoc-v0"),
        Level("PutNextLocal", "BabyAI-PutNextLocal-v0"),
        _single_room("SeqLocal", 8, 8, ("goto", "pickup"), ("seq",)),
        # quick, unseen: smaller rooms, other distractor counts
        Level("GoToLocalS7N5", "BabyAI-GoToLocalS7N5-v0"),
        _single_room("PickupLocalS7N6", 7, 6, ("pickup",), ("action",)),
        Level("PutNextS6N3", "BabyAI-PutNextS6N3-v0"),
        _single_room("SeqLocalS7N6", 7, 6, ("goto", "pickup", "putnext"), ("seq",)),
        # standard, seen: multi-room levels
        Level("GoToSeq", "BabyAI-GoToSeq-v0"),
        Level("SynthSeq", "BabyAI-SynthSeq-v0"),
        Level("BossLevel", "BabyAI-BossLevel-v0"),
        # standard, unseen
        Level("MiniBossLevel", "BabyAI-MiniBossLevel-v0"),
        Level("SynthLoc", "BabyAI-SynthLoc-v0"),
    )
}


LANGUAGES = ("grammar", "template")
LOOKS = ("varied", "plain")
# valid_unseen: the chance that each wording and look draw is a held-out form. At 0.5, a
# converged dialmat-no-mat's pseudo_valid SR fell from 0.439 (templates) to 0.364 but stayed
# level with valid_seen's (the unseen rooms are smaller, so easier): 0.8 makes it clearly harder.
UNSEEN_HELD_OUT = 0.8


@dataclass(frozen=True)
class SplitSpec:
    name: str
    levels: tuple[str, ...]
    per_level: int  # trajectories per level configuration
    seed_base: int  # seeds count up from here, so splits never share a seed
    held_out: float = 0.0  # chance that a wording or look draw comes from the held-out forms

    def __post_init__(self) -> None:
        if not 0.0 <= self.held_out <= 1.0:
            raise ValueError(
                f"split {self.name!r}: held_out must be in [0, 1], got {self.held_out}"
            )


@dataclass(frozen=True)
class DialGridConfig:
    splits: tuple[SplitSpec, ...]
    frame_size: int = 56  # egocentric RGB side, a multiple of BabyAI's 7x7 view
    ambiguity: float = 0.5  # share of subgoals with same-type distractors shown without colour
    max_steps: int = 100  # per subgoal episode; the agent's budget
    max_fails: int = 10  # actions that change nothing, as ALFRED's API failures
    seed: int = 0  # offsets every split's seeds: another seed, another dataset
    scale: float = 1.0  # multiplies every split's size (at least 1 trajectory per level)
    unseen_scale: float = 1.0  # multiplies valid_unseen's size again: more pseudo_valid and
    # pseudo_test episodes (the first ones stay the same: seeds count up), the same training data
    language: str = "grammar"  # or "template": one fixed sentence per subgoal type and answer
    noise: float = 0.15  # rate of each politeness, filler and connective wrapper (grammar)
    typos: float = 0.02  # per word of 4+ letters: two inner letters swapped (grammar)
    looks: str = "varied"  # or "plain": frames as minigrid renders them

    def __post_init__(self) -> None:
        if self.language not in LANGUAGES:
            raise ValueError(f"language must be one of {LANGUAGES}, got {self.language!r}")
        if self.looks not in LOOKS:
            raise ValueError(f"looks must be one of {LOOKS}, got {self.looks!r}")
        for name in ("noise", "typos"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.frame_size < 7 or self.frame_size % 7:
            raise ValueError(f"frame_size must be a positive multiple of 7, got {self.frame_size}")
        if not 0.0 <= self.ambiguity <= 1.0:
            raise ValueError(f"ambiguity must be in [0, 1], got {self.ambiguity}")
        if self.scale <= 0 or self.unseen_scale <= 0:
            raise ValueError(
                f"scale and unseen_scale must be > 0, got {self.scale} and {self.unseen_scale}"
            )
        if self.max_steps < 1 or self.max_fails < 1:
            raise ValueError("max_steps and max_fails must be >= 1")
        for split in self.splits:
            unknown = [name for name in split.levels if name not in LEVELS]
            if unknown:
                raise ValueError(
                    f"split {split.name!r}: unknown level {unknown[0]!r}; valid: "
                    + ", ".join(LEVELS)
                )

    def split(self, name: str) -> SplitSpec:
        return next(s for s in self.splits if s.name == name)

    def per_level(self, split: SplitSpec) -> int:
        scale = self.scale * (self.unseen_scale if split.name == "valid_unseen" else 1.0)
        return max(1, round(split.per_level * scale))

    @property
    def tile_size(self) -> int:
        return self.frame_size // 7

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DialGridConfig:
        splits = tuple(SplitSpec(**{**s, "levels": tuple(s["levels"])}) for s in data["splits"])
        return cls(**{**data, "splits": splits})


QUICK_SEEN = ("GoToLocal", "PickupLoc", "PutNextLocal", "SeqLocal")
QUICK_UNSEEN = ("GoToLocalS7N5", "PickupLocalS7N6", "PutNextS6N3", "SeqLocalS7N6")
STANDARD_SEEN = ("GoToSeq", "SynthSeq", "BossLevel")
STANDARD_UNSEEN = ("MiniBossLevel", "SynthLoc")


def _splits(seen: tuple, unseen: tuple, train: int, valid_seen: int, valid_unseen: int):
    """The three splits; seeds start 1e6 apart so no two splits ever share one."""
    return (
        SplitSpec("train", seen, train, 0),
        SplitSpec("valid_seen", seen, valid_seen, 1_000_000),
        SplitSpec("valid_unseen", unseen, valid_unseen, 2_000_000, UNSEEN_HELD_OUT),
    )


PRESETS: dict[str, dict[str, Any]] = {
    # ~2,600 trajectories in single rooms: about 25 s on 2 cores
    "quick": dict(splits=_splits(QUICK_SEEN, QUICK_UNSEEN, 500, 50, 100), max_steps=100),
    # the same levels and seeds in the first dialgrid's single templates and plain frames
    "quick-template": dict(
        splits=_splits(QUICK_SEEN, QUICK_UNSEEN, 500, 50, 100),
        max_steps=100,
        language="template",
        looks="plain",
    ),
    # quick with 2.1x the unseen trajectories: 569 subgoal episodes in pseudo_test (2x gave
    # 540), for a test that must see a +0.03 difference in SR
    "quick-large-unseen": dict(
        splits=_splits(QUICK_SEEN, QUICK_UNSEEN, 500, 50, 100), max_steps=100, unseen_scale=2.1
    ),
    # multi-room levels with doors, locks and long missions
    "standard": dict(splits=_splits(STANDARD_SEEN, STANDARD_UNSEEN, 2000, 100, 200), max_steps=600),
    # a few trajectories, for tests and smoke runs
    "tiny": dict(splits=_splits(QUICK_SEEN, QUICK_UNSEEN, 3, 1, 2)),
}


def preset(name: str, **overrides: Any) -> DialGridConfig:
    """The preset's config with `overrides` applied (fields of DialGridConfig, typed and
    checked by name as a run config's are)."""
    if name not in PRESETS:
        raise ValueError(f"unknown dialgrid preset {name!r}; valid: {', '.join(PRESETS)}")
    return apply(DialGridConfig(**PRESETS[name]), overrides, "dialgrid")
