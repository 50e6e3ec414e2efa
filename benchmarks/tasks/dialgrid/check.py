"""Score dialgrid's scripted agents on a dataset: what the task's words and questions are worth.

Per split (the first `episodes` subgoal episodes): the expert's replay (must give SR = PWSR =
1), a uniformly random policy, and the nearest-object agent with and without the Appearance
answer, over all episodes and over those whose instruction was made ambiguous.
"""

from __future__ import annotations

from pathlib import Path

from benchmarks.stats.metrics import summarize
from benchmarks.tasks.dataset import load_split
from benchmarks.tasks.dialgrid.env import DialGridEnv
from benchmarks.tasks.dialgrid.scripted import (
    AskAppearanceAgent,
    ExpertAgent,
    NearestAgent,
    RandomAgent,
)
from benchmarks.tasks.rollout import rollout

AGENTS = {
    "expert": ExpertAgent,
    "random": RandomAgent,
    "nearest": NearestAgent,
    "nearest+appearance": AskAppearanceAgent,
}


def run(root: str | Path, splits: list[str], episodes: int = 200) -> dict:
    env = DialGridEnv()
    out = {}
    for split in splits:
        loaded = load_split(root, split)
        eps = loaded.episodes()[:episodes]
        vague = [e for e in eps if e.subgoal.ambiguous]
        rows = {}
        for name, make in AGENTS.items():
            agent = make()
            outcomes = [rollout(env, e, agent) for e in eps]
            ambiguous = [o for o, e in zip(outcomes, eps) if e.subgoal.ambiguous]
            rows[name] = {"all": summarize(outcomes), "ambiguous": summarize(ambiguous)}
        out[split] = {
            "episodes": len(eps),
            "ambiguous": len(vague),
            "agents": rows,
            "load_errors": [str(e) for e in loaded.errors],
        }
    return out


def format_table(results: dict) -> str:
    lines = [
        "| split | agent | SR | PWSR | SR, ambiguous | PWSR, ambiguous |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for split, r in results.items():
        for name, m in r["agents"].items():
            a, v = m["all"], m["ambiguous"]
            lines.append(
                f"| {split} ({r['episodes']}, {r['ambiguous']} ambiguous) | {name} | "
                f"{a['sr']:.3f} | {a['pwsr']:.3f} | {v['sr']:.3f} | {v['pwsr']:.3f} |"
            )
    return "\n".join(lines)
