"""The oracle's answers as pure functions of poses and objects, in a speaker's phrasing.

The geometry is here; the words are the `Speaker`'s (`language.py`): DialFRED's templates by
default, a trajectory's own drawn phrasing when it has one.

Poses are (x, y, dir) with BabyAI's dir: 0 east (+x), 1 south (+y), 2 west, 3 north.
Bearings are DialFRED's: the angle from the agent's heading, clockwise, binned at 22.5 + 45k
degrees into eight words (`utils.objLocAns`); direction uses its coarser four-way rule
(`utils.dirAns`) against the expert's pose at the end of the subgoal.

>>> location_answer((3, 3, 0), "ball", "red", (5, 2))  # 2 ahead, 1 to the left
'The red ball is to your front left, 3 steps away.'
>>> direction_answer((3, 3, 0), (3, 3, 1))
'You should turn right.'
"""

from __future__ import annotations

import math

from benchmarks.tasks.dialgrid.language import TEMPLATE, Speaker

BINS = TEMPLATE.bearings  # DialFRED's eight bearing words, clockwise from ahead
DIR_VECS = ((1, 0), (0, 1), (-1, 0), (0, -1))


def egocentric(agent: tuple[int, int, int], pos: tuple[int, int]) -> tuple[int, int]:
    """(steps ahead, steps to the right) of `pos` seen from `agent`."""
    x, y, d = agent
    fx, fy = DIR_VECS[d]
    rx, ry = -fy, fx  # the right of a heading is the heading turned clockwise (y points down)
    dx, dy = pos[0] - x, pos[1] - y
    return dx * fx + dy * fy, dx * rx + dy * ry


def clockwise_angle(ahead: int, right: int) -> float:
    return math.degrees(math.atan2(right, ahead)) % 360.0


def bearing_index(agent: tuple[int, int, int], pos: tuple[int, int]) -> int:
    """Which of the eight bearings (0 ahead, clockwise) `pos` lies at."""
    ahead, right = egocentric(agent, pos)
    return int(((clockwise_angle(ahead, right) + 22.5) % 360.0) // 45.0)


def bearing(agent: tuple[int, int, int], pos: tuple[int, int]) -> str:
    return BINS[bearing_index(agent, pos)]


def location_answer(
    agent: tuple[int, int, int],
    obj_type: str,
    color: str,
    pos: tuple[int, int] | None,
    room: str | None = None,
    speaker: Speaker = TEMPLATE,
) -> str:
    """'The red ball is to your front left, 3 steps away.' (+ ', in the top left room')."""
    if pos is None:
        return speaker.location_answer(obj_type, color, None, 0, room)
    ahead, right = egocentric(agent, pos)
    steps = abs(ahead) + abs(right)  # grid steps, ignoring walls, as DialFRED's is straight-line
    return speaker.location_answer(obj_type, color, bearing_index(agent, pos), steps, room)


def appearance_answer(
    obj_type: str, color: str, door_state: str | None = None, speaker: Speaker = TEMPLATE
) -> str:
    """'The ball is red.'; a door also says whether it is locked, closed or open."""
    return speaker.appearance_answer(obj_type, color, door_state)


def direction_answer(
    agent: tuple[int, int, int], goal: tuple[int, int, int], speaker: Speaker = TEMPLATE
) -> str:
    """Which way to the expert's pose at the end of the subgoal.

    At the goal cell the answer is about the heading ("don't need to move" when it matches);
    elsewhere about the bearing of the goal cell: straight under 45 degrees (or from 315),
    right under 135, around under 225, else left.
    """
    if agent[:2] == goal[:2]:
        turn = (goal[2] - agent[2]) % 4
        return speaker.direction_answer(None if turn == 0 else turn)
    angle = clockwise_angle(*egocentric(agent, goal[:2]))
    if angle < 45 or angle >= 315:
        return speaker.direction_answer(0)
    return speaker.direction_answer(1 if angle < 135 else 2 if angle < 225 else 3)
