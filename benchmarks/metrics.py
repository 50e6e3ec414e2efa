"""Subgoal-episode metrics, DialFRED's and ALFRED's, named so they cannot be confused.

- SR: mean subgoal success.
- PWSR: mean of `success * min(1, L*/L)`, L* the expert's length, L the agent's (DialFRED's
  logged definition: an unweighted mean over episodes).
- PLW-SR: ALFRED's path-length-weighted aggregate, `sum(s * min(1, L*/L) * L*) / sum(L*)`.

>>> outcomes = [EpisodeOutcome("a:0", True, steps=4, expert_steps=2),
...             EpisodeOutcome("b:0", False, steps=9, expert_steps=6)]
>>> summarize(outcomes)["pwsr"], summarize(outcomes)["plw_sr"]
(0.25, 0.125)

Per-episode values, for paired statistics, come from `episode_values` on arrays:

>>> episode_values("pwsr", success=[1, 1, 0], steps=[4, 1, 9], expert_steps=[2, 2, 6])
array([0.5, 1. , 0. ])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

PER_EPISODE = ("sr", "pwsr")  # the metrics with a value per episode, which pairing needs


@dataclass(frozen=True)
class EpisodeOutcome:
    key: str  # "task_id:subgoal"
    success: bool
    steps: int  # L: the agent's actions, <<stop>> included
    expert_steps: int  # L*
    fails: int = 0
    questions: int = 0
    invalid_questions: int = 0

    def path_weighted(self) -> float:
        return float(path_weighted(self.success, self.steps, self.expert_steps))

    def to_dict(self) -> dict:
        return asdict(self)


def path_weighted(success, steps, expert_steps) -> np.ndarray:
    """PWSR's value of an episode, `success * min(1, L*/L)`, elementwise over arrays (L counts
    the `<<stop>>`, so it is at least 1; the max only keeps a malformed 0 from dividing)."""
    weight = np.minimum(1.0, np.asarray(expert_steps) / np.maximum(steps, 1))
    return np.asarray(success, dtype=float) * weight


def episode_values(metric: str, success, steps, expert_steps) -> np.ndarray:
    """Each episode's value of `metric` ("sr": its success; "pwsr": `path_weighted`), from
    arrays of the episodes' outcomes."""
    if metric == "sr":
        return np.asarray(success, dtype=float)
    if metric == "pwsr":
        return path_weighted(success, steps, expert_steps)
    raise ValueError(f"no per-episode values of metric {metric!r}; valid: {', '.join(PER_EPISODE)}")


def summarize(outcomes: Sequence[EpisodeOutcome]) -> dict[str, float]:
    """SR, PWSR, PLW-SR, questions per episode, invalid-question rate and mean failures."""
    if not outcomes:
        raise ValueError("no episode outcomes to summarize")
    n = len(outcomes)
    questions = sum(o.questions for o in outcomes)
    weight = sum(o.expert_steps for o in outcomes)
    return {
        "episodes": n,
        "sr": sum(o.success for o in outcomes) / n,
        "pwsr": sum(o.path_weighted() for o in outcomes) / n,
        "plw_sr": sum(o.path_weighted() * o.expert_steps for o in outcomes) / weight
        if weight
        else 0.0,
        "questions_per_episode": questions / n,
        "invalid_question_rate": sum(o.invalid_questions for o in outcomes) / questions
        if questions
        else 0.0,
        "mean_fails": sum(o.fails for o in outcomes) / n,
    }
