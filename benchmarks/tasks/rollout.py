"""Run an agent on subgoal episodes, one at a time or many at once, into `EpisodeOutcome`s.

An agent has `reset(env, episode)` and `act(env, frame) -> action index`; it may call
`env.ask(...)`, which the environment counts (`questions`, `invalid_questions`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from benchmarks.stats.metrics import EpisodeOutcome
from benchmarks.tasks.base import SubgoalEnv, VectorEnv
from benchmarks.tasks.episodes import SubgoalEpisode


class Agent(Protocol):
    def reset(self, env: SubgoalEnv, episode: SubgoalEpisode) -> None: ...

    def act(self, env: SubgoalEnv, frame: np.ndarray) -> int: ...


def rollout(env: SubgoalEnv, episode: SubgoalEpisode, agent: Agent) -> EpisodeOutcome:
    """One episode to its end."""
    frame = env.reset(episode)
    agent.reset(env, episode)
    while True:
        result = env.step(agent.act(env, frame))
        frame = result.frame
        if result.done:
            return _outcome(env, episode, result.success, result.steps, result.fails)


def rollout_many(
    venv: VectorEnv,
    episodes: Sequence[SubgoalEpisode],
    make_agent: Callable[[], Agent],
) -> list[EpisodeOutcome]:
    """Every episode, `venv.num_envs` at a time, stepped together (one action per env a tick)."""
    outcomes: list[EpisodeOutcome] = []
    for start in range(0, len(episodes), venv.num_envs):
        chunk = episodes[start : start + venv.num_envs]
        frames = venv.reset(chunk)
        agents = [make_agent() for _ in chunk]
        for agent, env, episode in zip(agents, venv.envs, chunk):
            agent.reset(env, episode)
        final: list[EpisodeOutcome | None] = [None] * len(chunk)
        while any(o is None for o in final):
            actions = [
                agent.act(env, frames[i]) if final[i] is None else 0
                for i, (agent, env) in enumerate(zip(agents, venv.envs))
            ]
            frames, _, results = venv.step(actions)
            for i, result in enumerate(results):
                if result is not None and result.done:
                    final[i] = _outcome(
                        venv.envs[i], chunk[i], result.success, result.steps, result.fails
                    )
        outcomes += final
    return outcomes


def _outcome(env, episode: SubgoalEpisode, success: bool, steps: int, fails: int) -> EpisodeOutcome:
    return EpisodeOutcome(
        episode.key,
        bool(success),
        steps,
        episode.expert_length,
        fails,
        getattr(env, "questions", 0),
        getattr(env, "invalid_questions", 0),
    )
