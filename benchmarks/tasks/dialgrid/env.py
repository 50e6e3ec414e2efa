"""dialgrid's online environment: subgoal episodes on BabyAI, with the oracle answering.

>>> import tempfile
>>> from benchmarks.tasks.dataset import load_split
>>> from benchmarks.tasks.dialgrid.config import DialGridConfig, SplitSpec
>>> from benchmarks.tasks.dialgrid.generate import generate
>>> root = tempfile.mkdtemp()
>>> _ = generate(DialGridConfig(splits=(SplitSpec("train", ("GoToLocal",), 1, 0),)), root,
...              jobs=1, progress=False)
>>> episode = load_split(root, "train").episodes()[0]
>>> env = DialGridEnv()
>>> env.reset(episode).shape
(56, 56, 3)
>>> for a in episode.trajectory.subgoal_actions(episode.index):  # the expert's own actions
...     result = env.step(ACTION_INDEX[a.action])
>>> result.success, result.done, result.steps == episode.expert_length
(True, True, True)
>>> env.ask("appearance", "no-such-object") is None
True
"""

from __future__ import annotations

import numpy as np

from benchmarks.tasks.base import StepResult, SubgoalEnv
from benchmarks.tasks.dialgrid import oracle, world
from benchmarks.tasks.dialgrid.language import TEMPLATE, Speaker
from benchmarks.tasks.dialgrid.look import Look
from benchmarks.tasks.dialgrid.world import ACTION_INDEX, ACTIONS, DROP, PICKUP, STOP, TOGGLE, Level
from benchmarks.tasks.episodes import QUESTION_TYPES, SubgoalEpisode

CHANGES = (PICKUP, DROP, TOGGLE)  # the actions that can change the grid or what is carried

__all__ = ["ACTION_INDEX", "DialGridEnv"]


class DialGridEnv(SubgoalEnv):
    """Reset to (trajectory, subgoal k): the level is rebuilt from its seed and the expert's
    actions before k are replayed; then the agent acts until success, <<stop>>, max_steps or
    max_fails. Success is the state check on the subgoal's specific target after every step.
    The limits are the dataset's (stored with each trajectory) unless given here.
    """

    actions = ACTIONS

    def __init__(self, max_steps: int | None = None, max_fails: int | None = None) -> None:
        if (max_steps is not None and max_steps < 1) or (max_fails is not None and max_fails < 1):
            raise ValueError("max_steps and max_fails must be >= 1")
        self.limits = max_steps, max_fails
        self._envs: dict[str, object] = {}  # one minigrid env per level configuration
        self.world = None  # the minigrid env of the current episode (scripted agents read it)
        # This episode's views by (agent position, direction, changes made so far): a view
        # depends on nothing else, and only a pickup, drop or toggle that did not fail changes
        # the grid or what the agent carries, so a revisited view is not drawn again (tested).
        self._views: dict[tuple, np.ndarray] = {}
        self._changes = 0
        self.episode: SubgoalEpisode | None = None
        self.done = True

    def reset(self, episode: SubgoalEpisode) -> np.ndarray:
        scene = episode.trajectory.scene
        try:
            level = Level(
                scene["level"]["name"],
                scene["level"]["env_id"],
                tuple(scene["level"]["kwargs"].items()),
            )
            seed, k = int(scene["seed"]), episode.index
            verb, ids, goal = scene["verbs"][k], scene["targets"][k], scene["end_pose"][k]
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(
                f"{episode.trajectory.path}: not a dialgrid trajectory (scene/dialgrid field "
                f"{exc} missing); dialgrid can only replay data it generated"
            ) from exc
        key = repr(level)
        if key not in self._envs:
            made = level.make()
            # minigrid's step() and reset() build a symbolic observation that nothing here reads
            # (frames come from world.frame): about a sixth of an online evaluation's time
            made.gen_obs = _no_observation
            self._envs[key] = made
        env = self.world = self._envs[key]
        world.quiet_reset(env, seed)
        objects = world.objects_by_id(env)  # ids refer to the objects as they are at reset
        for a in episode.trajectory.prefix_actions(k):
            env.step(ACTION_INDEX[a.action])
        self.targets = [objects[oid] for oid in ids]
        # the trajectory's own phrasing and look; data without them has DialFRED's and minigrid's
        spoken = scene.get("speaker")
        self.speaker = TEMPLATE if spoken is None else Speaker.from_dict(spoken)
        self.look = Look.from_dict(scene.get("look"))
        self.verb, self.goal = verb, tuple(goal)
        self.tile = int(scene.get("frame_size", 56)) // 7
        self.max_steps = self.limits[0] or int(scene.get("max_steps", 100))
        self.max_fails = self.limits[1] or int(scene.get("max_fails", 10))
        self.episode, self.done = episode, False
        self.steps = self.fails = self.questions = self.invalid_questions = 0
        self._views, self._changes = {}, 0
        return self._view()

    def step(self, action: int) -> StepResult:
        if self.done:
            raise RuntimeError("the episode is over; call reset() for the next one")
        if not 0 <= action < len(ACTIONS):
            raise ValueError(f"action {action} is not in 0..{len(ACTIONS) - 1} ({ACTIONS})")
        env = self.world
        self.steps += 1
        failed = False
        if action != STOP:
            before = world.state_before(env)
            env.step(action)
            failed = world.step_failed(env, action, before)
            self.fails += failed
            self._changes += not failed and action in CHANGES
        success = world.satisfied(env, self.verb, self.targets)
        self.done = (
            success
            or action == STOP
            or self.steps >= self.max_steps
            or self.fails >= self.max_fails
        )
        return StepResult(
            self._view(),
            self.done,
            success,
            failed,
            self.steps,
            self.fails,
        )

    def _view(self) -> np.ndarray:
        """The frame now, drawn once per view of the episode; a copy the caller may change."""
        env = self.world
        key = (tuple(env.agent_pos), env.agent_dir, self._changes)
        if key not in self._views:
            self._views[key] = world.frame(env, self.tile, self.look)
        return self._views[key].copy()

    def ask(self, qtype: str, noun: str | None = None) -> str | None:
        """Location, appearance (of a noun of this subgoal) or direction; None if invalid."""
        if self.episode is None:
            raise RuntimeError("call reset() before ask()")
        self.questions += 1
        env = self.world
        if qtype == "direction":
            return oracle.direction_answer(world.pose(env), self.goal, self.speaker)
        target = next((t for t in self.targets if t.type == noun), None)
        if qtype not in QUESTION_TYPES or target is None:
            self.invalid_questions += 1
            return None
        if qtype == "appearance":
            state = None
            if target.type == "door":
                state = "locked" if target.is_locked else "open" if target.is_open else "closed"
            return oracle.appearance_answer(target.type, target.color, state, self.speaker)
        pos = world.position(env, target)
        room = world.room_phrase(env, pos) if pos is not None else None
        return oracle.location_answer(
            world.pose(env), target.type, target.color, pos, room, self.speaker
        )


def _no_observation() -> None:
    return None
