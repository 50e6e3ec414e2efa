"""The BabyAI simulator as dialgrid uses it: levels, actions, objects, state checks, failures.

Everything that touches minigrid's internals is here, so the rest reads like the task.
Pitfalls it handles (see the task notes): levelgen prints on stdout during reset; instruction
leaves hold references to one episode's objects, so objects are re-found after every reset by
their id, the type, colour and position they had at reset.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import minigrid  # noqa: F401  (registers the BabyAI-* ids)
import numpy as np
from minigrid.core.grid import Grid
from minigrid.envs.babyai.core.levelgen import LevelGen
from minigrid.envs.babyai.core.verifier import (
    AfterInstr,
    AndInstr,
    BeforeInstr,
    GoToInstr,
    OpenInstr,
    PickupInstr,
    PutNextInstr,
)

from benchmarks.tasks.dialgrid.look import PLAIN, Look

# BabyAI's action ints under ALFRED-style names (drop puts the held object down, as PutObject;
# toggle opens a door or a box, as OpenObject; done is the agent's <<stop>>).
ACTIONS = (
    "RotateLeft_90",
    "RotateRight_90",
    "MoveAhead_25",
    "PickupObject",
    "PutObject",
    "OpenObject",
    "<<stop>>",
)
ACTION_INDEX = {name: i for i, name in enumerate(ACTIONS)}
LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, STOP = range(7)
OBJECTS = ("ball", "box", "door", "key")  # the object classes an interaction can be about
VERBS = {GoToInstr: "goto", PickupInstr: "pickup", OpenInstr: "open", PutNextInstr: "putnext"}


@dataclass(frozen=True)
class Level:
    """A BabyAI level configuration: a registered id, or minigrid's LevelGen with arguments."""

    name: str
    env_id: str | None = None  # e.g. "BabyAI-GoToLocal-v0"
    kwargs: tuple[tuple[str, Any], ...] = ()  # LevelGen arguments when env_id is None

    def make(self):
        """A fresh, unwrapped environment (the gym wrappers only add checks we do not need)."""
        if self.env_id is not None:
            return gym.make(self.env_id, **dict(self.kwargs)).unwrapped
        return LevelGen(**{k: list(v) if isinstance(v, tuple) else v for k, v in self.kwargs})

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "env_id": self.env_id, "kwargs": dict(self.kwargs)}


def quiet_reset(env, seed: int) -> None:
    with contextlib.redirect_stdout(io.StringIO()):  # levelgen prints "Sampling rejected: ..."
        env.reset(seed=seed)


def leaves(instr) -> list:
    """The action leaves of an instruction tree in execution order.

    "A, then B" and "A and B" run A first (the bot does A first in "and"); "A after you B"
    runs B first.
    """
    if isinstance(instr, BeforeInstr | AndInstr):
        return leaves(instr.instr_a) + leaves(instr.instr_b)
    if isinstance(instr, AfterInstr):
        return leaves(instr.instr_b) + leaves(instr.instr_a)
    return [instr]


def leaf_descs(leaf) -> list:
    """The object descriptions of a leaf: [desc], or [moved, fixed] for put-next."""
    return [leaf.desc_move, leaf.desc_fixed] if isinstance(leaf, PutNextInstr) else [leaf.desc]


def object_id(obj, pos=None) -> str:
    """Stable across resets of one seed: type, colour and the position at reset."""
    x, y = obj.cur_pos if pos is None else pos
    return f"{obj.type}|{obj.color}|{int(x)}|{int(y)}"


def objects_by_id(env) -> dict[str, Any]:
    """Every object on the grid right now, by id (call right after reset)."""
    found = {}
    for i in range(env.grid.width):
        for j in range(env.grid.height):
            cell = env.grid.get(i, j)
            if cell is not None and cell.type in OBJECTS:
                found[object_id(cell, (i, j))] = cell
    return found


def position(env, obj) -> tuple[int, int] | None:
    """Where `obj` lies, or None while the agent carries it."""
    if env.carrying is obj:
        return None
    return int(obj.cur_pos[0]), int(obj.cur_pos[1])


def adjacent(a: tuple[int, int] | None, b: tuple[int, int] | None) -> bool:
    return a is not None and b is not None and abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1


def satisfied(env, verb: str, targets: list) -> bool:
    """The state check of one subgoal on its specific target object(s)."""
    if verb == "goto":
        return position(env, targets[0]) == tuple(int(v) for v in env.front_pos)
    if verb == "pickup":
        return env.carrying is targets[0]
    if verb == "open":
        return bool(targets[0].is_open)
    moved, fixed = targets  # putnext: the moved object is down, next to the fixed one
    return adjacent(position(env, moved), position(env, fixed))


def step_failed(env, action: int, before: tuple) -> bool:
    """An action that changed nothing, the analogue of a THOR API failure."""
    pos, carrying, front, front_open = before
    if action == FORWARD:
        return tuple(env.agent_pos) == pos  # into a wall, an object or a closed door
    if action in (PICKUP, DROP):
        return env.carrying is carrying  # nothing picked up / nothing put down
    if action == TOGGLE:
        after = env.grid.get(*env.front_pos)
        return after is front and (front is None or getattr(front, "is_open", None) == front_open)
    return False


def state_before(env) -> tuple:
    front = env.grid.get(*env.front_pos)
    return tuple(env.agent_pos), env.carrying, front, getattr(front, "is_open", None)


def frame(env, tile_size: int, look: Look = PLAIN) -> np.ndarray:
    """The egocentric RGB view, uint8 (7 * tile, 7 * tile, 3), in the trajectory's look.

    Pixel for pixel `look.apply(env.get_frame(highlight=False, tile_size=tile_size,
    agent_pov=True))` (tested), at half its cost: minigrid's POV render compares every cell's
    position with the agent's through `np.array_equal` and draws the look over the whole frame,
    while a tile, as minigrid's own tile cache assumes, depends only on the cell's encoding, the
    agent's triangle and the visibility highlight, and a look acts on each pixel alone. So each
    tile is drawn once, in its look, and a frame is 49 cached tiles put side by side.
    """
    grid, visible = env.gen_obs_grid()  # minigrid's view: the slice, rotation and occlusion
    size = env.agent_view_size
    agent = (size // 2, size - 1)  # where the POV render puts the agent, facing up
    out = np.empty((grid.height * tile_size, grid.width * tile_size, 3), np.uint8)
    tiles = _TILES.setdefault((look, tile_size), {})  # hashed once a frame, not once a cell
    for j in range(grid.height):
        for i in range(grid.width):
            cell = grid.get(i, j)
            here, lit = (i, j) == agent, bool(visible[i, j])
            key = (cell.encode() if cell else None, here, lit)
            tile = tiles.get(key)
            if tile is None:
                drawn = Grid.render_tile(cell, 3 if here else None, lit, tile_size)
                # minigrid's tiles are float means of the supersampled pixels; its frame
                # truncates them to uint8 as it copies them in, and so does this
                tile = tiles[key] = look.apply(drawn.astype(np.uint8))
            out[j * tile_size : (j + 1) * tile_size, i * tile_size : (i + 1) * tile_size] = tile
    return out


# (look, tile size) -> (cell encoding, agent's cell, highlighted) -> the tile in that look: a
# few hundred tiles at most (object kinds x colours x states x looks), as minigrid's own cache.
_TILES: dict[tuple, dict[tuple, np.ndarray]] = {}


def pose(env) -> tuple[int, int, int]:
    return int(env.agent_pos[0]), int(env.agent_pos[1]), int(env.agent_dir)


def room_phrase(env, pos: tuple[int, int]) -> str | None:
    """Where `pos` is, in words, in multi-room levels; None in single-room ones."""
    if env.num_rows * env.num_cols == 1:
        return None
    room = env.room_from_pos(*pos)
    if room is env.room_from_pos(*env.agent_pos):
        return "the room you are in"
    rows = _names(env.num_rows, ("top", "middle", "bottom"))
    cols = _names(env.num_cols, ("left", "center", "right"))
    for j in range(env.num_rows):
        for i in range(env.num_cols):
            if env.get_room(i, j) is room:
                return f"the {rows[j]} {cols[i]} room"
    return None


def _names(n: int, three: tuple[str, ...]) -> list[str]:
    if n == 3:
        return list(three)
    if n == 2:
        return [three[0], three[2]]
    return [f"{k + 1}." for k in range(n)]


def layout_hash(env) -> str:
    """What makes two episodes "the same layout": grid, agent pose and mission."""
    h = hashlib.sha1(env.grid.encode().tobytes())
    h.update(repr((pose(env), env.mission)).encode())
    return h.hexdigest()[:16]
