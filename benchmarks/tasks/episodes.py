"""The episode objects every task yields: a trajectory of subgoals, and one subgoal episode of it.

The built-in task and the DialFRED loader both produce these (both read the ALFRED/DialFRED
`traj_data.json` schema), so training, evaluation and metrics never know where data came from.

>>> sg = Subgoal(0, "go to the ball", ("goto",), ("ball",))
>>> traj = Trajectory("t0", "train", "dialgrid", "go to the ball", (sg,),
...                   (LowAction("MoveAhead_25", 0), LowAction("RotateLeft_90", 0)))
>>> [(e.key, e.expert_length) for e in traj.episodes()]
[('t0:0', 2)]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.tasks.frames import load_frames

QUESTION_TYPES = ("location", "appearance", "direction")  # DialFRED's three, in its order


@dataclass(frozen=True)
class LowAction:
    action: str  # the discrete action name, e.g. "MoveAhead_25"
    high_idx: int  # the subgoal it belongs to
    object: str | None = None  # the object class of an interaction, e.g. "ball"


@dataclass(frozen=True)
class Answer:
    """An oracle answer stored with the data (DialFRED's answer pickles, our generator's QA)."""

    qtype: str  # one of QUESTION_TYPES
    noun: str | None  # None for direction, which is about no object
    text: str


@dataclass(frozen=True)
class Subgoal:
    index: int  # high_idx
    instruction: str  # as shown to the agent (possibly made ambiguous)
    verbs: tuple[str, ...]
    nouns: tuple[str, ...]  # the objects a question may be about; any other noun is invalid
    answers: tuple[Answer, ...] = ()  # the oracle's answers at the subgoal's start
    necessary: tuple[tuple[str, str | None], ...] = ()  # (qtype, noun) labels; () means "none"
    ambiguous: bool = False  # the shown instruction does not single out the target

    def answer(self, qtype: str, noun: str | None = None) -> str | None:
        """The stored answer, or None when the question is invalid for this subgoal."""
        for a in self.answers:
            if a.qtype == qtype and (qtype == "direction" or a.noun == noun):
                return a.text
        return None


@dataclass(frozen=True)
class Trajectory:
    """One `traj_data.json`: the expert's low actions tagged by subgoal, and the subgoals."""

    task_id: str
    split: str
    source: str  # "dialgrid", "alfred", "dialfred", "alfred-test" or "dialfred-test"
    goal: str  # the task description (turk_annotations task_desc)
    subgoals: tuple[Subgoal, ...]
    low_actions: tuple[LowAction, ...] = ()  # empty for DialFRED challenge test files
    image_actions: tuple[int, ...] = ()  # images[i].low_idx: the action each frame precedes
    path: Path | None = None  # the traj_data.json it was read from
    frames_path: Path | None = None  # frames.npz, or a raw_images folder
    image_names: tuple[str, ...] = ()
    scene: dict[str, Any] = field(default_factory=dict, compare=False)  # what replays it

    def subgoal_actions(self, k: int) -> list[LowAction]:
        return [a for a in self.low_actions if a.high_idx == k]

    def prefix_actions(self, k: int) -> list[LowAction]:
        """The expert's actions before subgoal k: what a subgoal episode replays."""
        return [a for a in self.low_actions if a.high_idx < k]

    def episodes(self) -> list[SubgoalEpisode]:
        """The subgoal episodes: every subgoal with expert actions (ALFRED skips empty ones and
        the NoOp); without a plan (challenge test files) every subgoal."""
        if not self.low_actions:
            return [SubgoalEpisode(self, sg.index) for sg in self.subgoals]
        lengths = np.bincount([a.high_idx for a in self.low_actions], minlength=len(self.subgoals))
        return [SubgoalEpisode(self, sg.index) for sg in self.subgoals if lengths[sg.index] > 0]

    def frames(self) -> np.ndarray:
        """All frames, uint8 (N, H, W, 3); frame i precedes action image_actions[i]."""
        return load_frames(self.frames_path, self.image_names, f"{self.task_id!r} ({self.path})")


@dataclass(frozen=True)
class SubgoalEpisode:
    """Subgoal k of a trajectory: replay the expert up to k, then the agent acts."""

    trajectory: Trajectory
    index: int

    @property
    def subgoal(self) -> Subgoal:
        return self.trajectory.subgoals[self.index]

    @property
    def key(self) -> str:
        return f"{self.trajectory.task_id}:{self.index}"

    @property
    def expert_length(self) -> int:
        return len(self.trajectory.subgoal_actions(self.index))
