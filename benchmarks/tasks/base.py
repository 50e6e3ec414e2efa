"""What a task is: data it can make or read, and an online environment of subgoal episodes.

A task plugin returns a `Task`; `SubgoalEnv` is the seam for simulators (dialgrid's BabyAI
environment here; an AI2-THOR adapter for real DialFRED data would implement the same three
methods), and `VectorEnv` steps many of them at once so a policy can act on a batch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.tasks.dataset import LoadResult, load_split
from benchmarks.tasks.episodes import SubgoalEpisode


@dataclass(frozen=True)
class StepResult:
    frame: np.ndarray  # uint8 (H, W, 3), after the action
    done: bool  # success, <<stop>>, max_steps or max_fails
    success: bool  # the subgoal's state check holds
    failed: bool  # this action changed nothing (an API failure)
    steps: int  # actions taken in this episode, <<stop>> included
    fails: int


class SubgoalEnv(ABC):
    """One subgoal episode at a time: reset to (trajectory, k), step, ask the oracle."""

    actions: tuple[str, ...]  # the action vocabulary; step() takes indices into it

    @abstractmethod
    def reset(self, episode: SubgoalEpisode) -> np.ndarray:
        """Replay the expert up to the subgoal; return the first frame the agent sees."""

    @abstractmethod
    def step(self, action: int) -> StepResult: ...

    @abstractmethod
    def ask(self, qtype: str, noun: str | None = None) -> str | None:
        """The oracle's answer now, or None when the question is invalid for this subgoal."""


class TaskUnsupportedError(NotImplementedError):
    """The task does not offer this (no generator, no simulator here): by design, not unfinished."""


class Task(ABC):
    """A benchmark task: its action and object vocabularies, data and environment."""

    name: str
    description: str = ""
    actions: tuple[str, ...] = ()
    objects: tuple[str, ...] = ()  # object classes of interactions, for an object head
    presets: tuple[str, ...] = ()  # those generate() knows; () when the data comes from elsewhere

    def generate(self, preset: str, out: str | Path, **options: Any) -> dict:
        raise TaskUnsupportedError(
            f"task {self.name!r} does not generate data; point it at an existing dataset folder"
        )

    def load(self, root: str | Path, split: str) -> LoadResult:
        return load_split(root, split)

    def make_env(self, **options: Any) -> SubgoalEnv:
        raise TaskUnsupportedError(f"task {self.name!r} has no online environment")


class TextTask(Task):
    """A sentence-classification task, the text kind's data: labelled examples per split.

    `examples(root, split)` returns objects with `key` (unique in the split), `text` and
    `label` (an index into `labels`). The text kind trains on "train", measures seen accuracy
    on its `eval.seen_split` and evaluates on the split an ablation names (any but "train").
    A plugin's task with data of its own needs no `generate`: point `data` at its folder.
    """

    labels: tuple[str, ...] = ()
    splits: tuple[str, ...] = ("train", "valid", "test")

    @abstractmethod
    def examples(self, root: str | Path, split: str) -> list:
        """The split's examples, in a fixed order."""

    def load(self, root: str | Path, split: str) -> LoadResult:
        raise TaskUnsupportedError(
            f"task {self.name!r} has examples, not trajectories: use its examples(root, split)"
        )


class VectorEnv:
    """Many environments stepped together; finished ones stay finished until the next reset.

    >>> import numpy as np
    >>> from benchmarks.tasks.dialgrid import DialGridTask
    >>> venv = VectorEnv(DialGridTask().make_env, 3)
    >>> venv.num_envs
    3
    """

    def __init__(self, make_env: Callable[[], SubgoalEnv], n: int) -> None:
        if n < 1:
            raise ValueError(f"VectorEnv needs n >= 1, got {n}")
        self.envs = [make_env() for _ in range(n)]
        self.done = np.ones(n, dtype=bool)
        self.frames: np.ndarray | None = None

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    def reset(self, episodes: Sequence[SubgoalEpisode]) -> np.ndarray:
        """Start `episodes` (at most num_envs) in envs 0..len-1; frames (len, H, W, 3)."""
        if len(episodes) > self.num_envs:
            raise ValueError(f"{len(episodes)} episodes for {self.num_envs} environments")
        self.done[:] = True
        self.done[: len(episodes)] = False
        self.frames = np.stack([env.reset(ep) for env, ep in zip(self.envs, episodes)])
        return self.frames

    def step(
        self, actions: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray, list[StepResult | None]]:
        """Step every running env; returns frames, done flags and results (None where idle)."""
        if self.frames is None:
            raise RuntimeError("call reset() before step()")
        results: list[StepResult | None] = [None] * len(self.frames)
        for i, action in enumerate(actions[: len(self.frames)]):
            if self.done[i]:
                continue
            result = self.envs[i].step(int(action))
            results[i] = result
            self.frames[i] = result.frame
            self.done[i] = result.done
        return self.frames, self.done[: len(self.frames)].copy(), results

    def ask(self, i: int, qtype: str, noun: str | None = None) -> str | None:
        return self.envs[i].ask(qtype, noun)
