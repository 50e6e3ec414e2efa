"""Subgoal-episode metrics, DialFRED's and ALFRED's, named so they cannot be confused.

- SR: mean subgoal success.
- PWSR: mean of success * min(1, L*/L), L* the expert's length, L the agent's (DialFRED's logged
  definition: an unweighted mean over episodes).
- PLW-SR: ALFRED's path-length-weighted aggregate, sum(s * min(1, L*/L) * L*) / sum(L*).

>>> outcomes = [EpisodeOutcome("a:0", True, steps=4, expert_steps=2),
...             EpisodeOutcome("b:0", False, steps=9, expert_steps=6)]
>>> summarize(outcomes)["pwsr"], summarize(outcomes)["plw_sr"]
(0.25, 0.125)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass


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
        return float(self.success) * min(1.0, self.expert_steps / max(self.steps, 1))

    def to_dict(self) -> dict:
        return asdict(self)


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
