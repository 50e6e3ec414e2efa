"""Scripted agents for dialgrid: the expert, a random policy, and two that read the grid.

`NearestAgent` and `AskAppearanceAgent` measure what the task's language and questions are
worth: both see the grid (privileged) and plan shortest paths, but choose their target only from
the words they were given. The first takes the nearest object matching the shown instruction;
the second first asks the oracle for the appearance of each object and filters by its colour.
The gap between them on ambiguous instructions is the value of asking.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from benchmarks.tasks.dialgrid import world
from benchmarks.tasks.dialgrid.language import colour_named, mentions
from benchmarks.tasks.dialgrid.oracle import DIR_VECS
from benchmarks.tasks.dialgrid.world import (
    ACTION_INDEX,
    DROP,
    FORWARD,
    LEFT,
    PICKUP,
    RIGHT,
    STOP,
    TOGGLE,
)
from benchmarks.tasks.episodes import SubgoalEpisode


class ExpertAgent:
    """Replays the expert's actions of the subgoal: SR = PWSR = 1 by construction."""

    def reset(self, env, episode: SubgoalEpisode) -> None:
        self.actions = [
            ACTION_INDEX[a.action] for a in episode.trajectory.subgoal_actions(episode.index)
        ]
        self.t = 0

    def act(self, env, frame) -> int:
        self.t += 1
        return self.actions[self.t - 1] if self.t <= len(self.actions) else STOP


class RandomAgent:
    """Uniform over the six moves (never <<stop>>), seeded per episode."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def reset(self, env, episode: SubgoalEpisode) -> None:
        self.rng = np.random.default_rng([self.seed, *episode.key.encode()])

    def act(self, env, frame) -> int:
        return int(self.rng.integers(0, STOP))


class NearestAgent:
    """Goes for the nearest objects that fit the instruction's words."""

    ask = False

    def reset(self, env, episode: SubgoalEpisode) -> None:
        u = env.world
        words = mentions(episode.subgoal.instruction)
        colors = {}
        if self.ask:
            for _, kind in words:
                found = colour_named(env.ask("appearance", kind) or "")
                if found:
                    colors[kind] = found
        chosen = []
        for color, kind in words:
            color = color or colors.get(kind)
            fits = [
                o
                for o in world.objects_by_id(u).values()
                if o.type == kind
                and (not color or o.color == color)
                and all(o is not c for c in chosen)
            ]
            here = world.pose(u)[:2]
            chosen.append(min(fits, key=lambda o: _distance(u, here, o)) if fits else None)
        self.verb = env.verb
        self.objects = chosen

    def act(self, env, frame) -> int:
        u = env.world
        wanted = 2 if self.verb == "putnext" else 1  # a misspelt noun is one it cannot read
        if len(self.objects) < wanted or any(o is None for o in self.objects):
            return STOP
        target = self.objects[0]
        if self.verb == "goto":
            return _go(u, lambda x, y, d: _front(x, y, d) == world.position(u, target))
        if self.verb == "open":
            if tuple(u.front_pos) == world.position(u, target):
                return TOGGLE
            return _go(u, lambda x, y, d: _front(x, y, d) == world.position(u, target))
        if u.carrying is not target:  # pickup, and the first half of put-next
            if u.carrying is not None:
                return DROP if u.grid.get(*u.front_pos) is None else LEFT
            if tuple(u.front_pos) == world.position(u, target):
                return PICKUP
            return _go(u, lambda x, y, d: _front(x, y, d) == world.position(u, target))
        if self.verb == "pickup":
            return STOP
        fixed = world.position(u, self.objects[1])

        def drop_spot(x, y, d):
            fx, fy = _front(x, y, d)
            return u.grid.get(fx, fy) is None and world.adjacent((fx, fy), fixed)

        if drop_spot(*world.pose(u)):
            return DROP
        return _go(u, drop_spot)


class AskAppearanceAgent(NearestAgent):
    """NearestAgent after asking the appearance of each object of the subgoal."""

    ask = True


def _front(x: int, y: int, d: int) -> tuple[int, int]:
    return x + DIR_VECS[d][0], y + DIR_VECS[d][1]


def _distance(u, here, obj) -> int:
    pos = world.position(u, obj)
    return 0 if pos is None else abs(pos[0] - here[0]) + abs(pos[1] - here[1])


def _go(u, goal) -> int:
    """The first action of a shortest path (turns and moves) to a pose where goal(x, y, d)."""
    start = world.pose(u)
    if goal(*start):
        return STOP
    first = {start: None}
    queue = deque([start])
    while queue:
        x, y, d = queue.popleft()
        fx, fy = _front(x, y, d)
        cell = u.grid.get(fx, fy)
        moves = [(LEFT, (x, y, (d - 1) % 4)), (RIGHT, (x, y, (d + 1) % 4))]
        if cell is None or cell.can_overlap() or (cell.type == "door" and not cell.is_locked):
            moves.append((FORWARD, (fx, fy, d)))
        for action, state in moves:
            if state in first:
                continue
            first[state] = first[(x, y, d)] if first[(x, y, d)] is not None else action
            if goal(*state):
                step = first[state]
                front = u.grid.get(*u.front_pos)
                if (
                    step == FORWARD
                    and front is not None
                    and front.type == "door"
                    and not front.is_open
                ):
                    return TOGGLE  # open the door on the way
                return step
            queue.append(state)
    return STOP  # unreachable
