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

Robust accuracy (`policies.robust`) has one value per expert demo, the fraction of its steps
predicted right: `acc` at the clean point, `rob@R` under attack at radius R r on all four input
projections, `rob-mat@R` on the variant's own MAT sites. Each demo counts once, as an episode
does in SR:

>>> block = {"attack": {"radii": [0.01], "sets": {"all": ["txt"]}},
...          "demos": [{"key": "a:0", "steps": 4, "clean": 4, "robust": {"all": [2]}},
...                    {"key": "b:0", "steps": 2, "clean": 1, "robust": {"all": [0]}}]}
>>> robust_summary(block)
{'acc': 0.75, 'rob@0.01': 0.25}
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

PER_EPISODE = ("sr", "pwsr")  # the metrics with a value per episode, which pairing needs
CLEAN_ACCURACY = "acc"  # teacher-forced action accuracy on the split's demos, clean
ALL_SITES = "all"  # the attacked set of all four input projections (policies.robust.ALL)
# Names in words of the metrics whose upper-cased name would not read (SR, PWSR do).
METRIC_LABELS = {"seen_acc": "seen acc.", "heldout_acc": "held-out acc."}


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


def robust_metric(radius: float, sites: str = ALL_SITES) -> str:
    """The name of robust accuracy at `radius` on a site set: `rob@0.01`, `rob-mat@0.01`.

    >>> robust_metric(0.003), robust_metric(0.1, "mat"), parse_robust("rob-mat@0.1")
    ('rob@0.003', 'rob-mat@0.1', ('mat', 0.1))
    """
    return f"rob@{radius:g}" if sites == ALL_SITES else f"rob-{sites}@{radius:g}"


def parse_robust(metric: str) -> tuple[str, float] | None:
    """(site set, radius) of a robust metric's name; None for any other metric."""
    head, at, radius = metric.partition("@")
    if not at or not (head == "rob" or head.startswith("rob-")):
        return None
    try:
        return (head[4:] or ALL_SITES), float(radius)
    except ValueError:
        return None


def robust_metrics(block: dict) -> list[str]:
    """The metrics a robust block (an eval file's `robust`) has a value of, in table order:
    `acc`, then every radius of each site set."""
    attack = block["attack"]
    names = [CLEAN_ACCURACY]
    for sites in attack["sets"]:
        names += [robust_metric(r, sites) for r in attack["radii"]]
    return names


def demo_values(block: dict, metric: str) -> dict[str, float]:
    """Each demo's value of a robust metric (`acc`, `rob@R`, `rob-mat@R`), by demo key: the
    fraction of its steps right at the clean point, or right after every iterate at radius R."""
    demos = block["demos"]
    if metric == CLEAN_ACCURACY:
        return {d["key"]: d["clean"] / d["steps"] for d in demos}
    parsed = parse_robust(metric)
    attack = block["attack"]
    if parsed is None or parsed[0] not in attack["sets"] or parsed[1] not in attack["radii"]:
        raise ValueError(
            f"no per-demo values of metric {metric!r} here; valid: "
            f"{', '.join(robust_metrics(block))}"
        )
    sites, radius = parsed
    i = attack["radii"].index(radius)
    return {d["key"]: d["robust"][sites][i] / d["steps"] for d in demos}


def robust_summary(block: dict) -> dict[str, float]:
    """The mean over demos of each robust metric (`robust_metrics`)."""
    return {m: float(np.mean(list(demo_values(block, m).values()))) for m in robust_metrics(block)}
