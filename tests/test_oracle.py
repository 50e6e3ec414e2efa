"""The oracle's answers are true of the simulator: checked by hand and by minigrid's own view."""

import math
import re

import pytest

from benchmarks.tasks.dataset import load_split
from benchmarks.tasks.dialgrid import world
from benchmarks.tasks.dialgrid.oracle import (
    BINS,
    appearance_answer,
    direction_answer,
    location_answer,
)
from benchmarks.tasks.dialgrid.scripted import RandomAgent

# agent at (3, 3); dir 0 faces east (+x), 1 south (+y), 2 west, 3 north
HAND = [
    ((3, 3, 0), (6, 3), "The red ball is in front of you, 3 steps away."),
    ((3, 3, 0), (3, 5), "The red ball is to your right, 2 steps away."),  # south is right of east
    ((3, 3, 3), (3, 5), "The red ball is behind you, 2 steps away."),
    ((3, 3, 1), (2, 4), "The red ball is to your front right, 2 steps away."),  # west: right
    ((3, 3, 2), (4, 4), "The red ball is to your rear left, 2 steps away."),
    ((3, 3, 3), (4, 2), "The red ball is to your front right, 2 steps away."),
    ((3, 3, 0), (4, 3), "The red ball is in front of you, 1 step away."),
]


@pytest.mark.parametrize(("agent", "pos", "expected"), HAND)
def test_location_by_hand(agent, pos, expected):
    assert location_answer(agent, "ball", "red", pos) == expected


def test_location_room_and_carried():
    assert location_answer((3, 3, 0), "key", "grey", (9, 3), "the top right room") == (
        "The grey key is in front of you, 6 steps away, in the top right room."
    )
    assert location_answer((3, 3, 0), "key", "grey", None) == "You are holding the grey key."


def test_direction_by_hand():
    assert direction_answer((3, 3, 0), (3, 3, 0)) == "You don't need to move."
    assert direction_answer((3, 3, 0), (3, 3, 2)) == "You should turn around."
    assert direction_answer((3, 3, 0), (3, 3, 3)) == "You should turn left."
    assert direction_answer((3, 3, 0), (7, 4, 0)) == "You should go straight ahead."  # 14 deg
    assert direction_answer((3, 3, 0), (4, 4, 0)) == "You should turn right."  # 45 deg exactly
    assert direction_answer((3, 3, 0), (1, 3, 1)) == "You should turn around."
    assert direction_answer((3, 3, 1), (5, 3, 1)) == "You should turn left."  # east of south-facing


def test_appearance_templates():
    assert appearance_answer("ball", "red") == "The ball is red."
    assert appearance_answer("door", "blue", "locked") == "The door is blue and locked."


LOC = re.compile(r"The (\w+) (\w+) is (.+), (\d+) steps? away(?:, in (.+))?\.")


def _second_route(u, pos):
    """Ahead/right from minigrid's own view projection (agent at the view's bottom centre)."""
    vx, vy = u.get_view_coords(*pos)
    return (u.agent_view_size - 1) - vy, vx - u.agent_view_size // 2


def _bin_from_tangents(ahead, right):
    """The eight 45-degree sectors by comparing against tan(22.5 deg), without atan2."""
    t = math.tan(math.radians(22.5))
    if abs(right) <= t * ahead and ahead > 0:
        return "in front of you"
    if abs(right) <= t * -ahead and ahead < 0:
        return "behind you"
    if abs(ahead) < t * abs(right):
        return "to your right" if right > 0 else "to your left"
    if ahead > 0:
        return "to your front right" if right > 0 else "to your front left"
    return "to your rear right" if right > 0 else "to your rear left"


def test_live_answers_are_true_of_the_simulator(tiny_template_dataset, dialgrid_env):
    """DialFRED's templates, word for word (the grammar's phrasings: test_grammar.py)."""
    checked = 0
    for split in ("train", "valid_unseen"):
        for episode in load_split(tiny_template_dataset, split).episodes():
            env = dialgrid_env
            env.reset(episode)
            agent = RandomAgent(seed=3)
            agent.reset(env, episode)
            for _ in range(6):  # ask at several poses along a random walk
                u = env.world
                for target in env.targets:
                    # two objects of one type (put the box next to the box): the moved one
                    first = next(t for t in env.targets if t.type == target.type)
                    app = env.ask("appearance", target.type)
                    assert app.startswith(f"The {first.type} is {first.color}")
                    loc = env.ask("location", target.type)
                    pos = world.position(u, first)
                    if pos is None:
                        assert loc == f"You are holding the {first.color} {first.type}."
                        continue
                    color, kind, where, steps, _ = LOC.fullmatch(loc).groups()
                    assert (color, kind) == (first.color, first.type)
                    ahead, right = _second_route(u, pos)
                    assert int(steps) == abs(ahead) + abs(right)
                    assert where == _bin_from_tangents(ahead, right) and where in BINS
                    checked += 1
                direction = env.ask("direction")
                goal = env.goal
                if tuple(u.agent_pos) == tuple(goal[:2]):
                    assert (direction == "You don't need to move.") == (u.agent_dir == goal[2])
                else:
                    ahead, right = _second_route(u, goal[:2])
                    if ahead > abs(right):
                        assert direction == "You should go straight ahead."
                    if -ahead > abs(right):
                        assert direction == "You should turn around."
                assert env.ask("appearance", "lava") is None  # not in the subgoal: invalid
                if env.step(agent.act(env, None)).done:
                    break
    assert checked > 30
