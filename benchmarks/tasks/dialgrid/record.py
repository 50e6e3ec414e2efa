"""Record one trajectory: the BabyAI bot's demo, split into subgoals, with answers and labels.

One persistent bot runs the whole mission (fresh per-subgoal bots are fragile). A subgoal ends at
the first step where its state check holds for one of the objects its description matched at
reset; that object becomes *the* target, and its episode's success is the check on it alone. A
subgoal already satisfied when reached gets no actions and no episode (as DialFRED skips NoOp).

The oracle's answers stored with the data are those at the subgoal's start, in the trajectory's
speaker's phrasing (stored with it, for the online oracle). The instruction shown drops colour
and location words, at rate `ambiguity`, when the grid holds other objects of the target's type;
its wording is drawn from the grammar (`language.py`) and every frame is shown in the
trajectory's look (`look.py`), each at the split's held-out rate. The draws use their own random
streams, so the template-language, plain-look data are those of the first dialgrid, byte for byte.

"Necessary question" labels, for Questioner pretraining:

- ("appearance", noun) when the shown words match more than one object in the grid;
- ("location", noun) when the target is out of the agent's view at the subgoal's start.
"""

from __future__ import annotations

import zlib
from importlib import metadata
from typing import Any

import numpy as np
from minigrid.utils.baby_ai_bot import BabyAIBot

from benchmarks.tasks.dialgrid import language, oracle, world
from benchmarks.tasks.dialgrid.config import DialGridConfig
from benchmarks.tasks.dialgrid.language import Draw, Speaker
from benchmarks.tasks.dialgrid.look import PLAIN, draw_look
from benchmarks.tasks.dialgrid.world import Level

HIGH_VERBS = {  # our verbs in DialFRED's high_pddl (a list of ALFRED verbs per merged subgoal)
    "goto": ["GotoLocation"],
    "pickup": ["PickupObject"],
    "open": ["OpenObject"],
    "putnext": ["PickupObject", "PutObject"],
}
LANGUAGE_STREAM, LOOK_STREAM = 1, 2  # random streams apart from the ambiguity draws (0)


class Rejected(Exception):
    """This seed makes no usable trajectory (the bot failed, or no subgoal needs an action)."""


def record(env, level: Level, seed: int, split: str, cfg: DialGridConfig):
    """(traj_data dict, frames uint8 (T+1, H, W, 3)) for one seed, or raise Rejected."""
    world.quiet_reset(env, seed)
    objects = world.objects_by_id(env)
    ids = {id(obj): oid for oid, obj in objects.items()}
    tree = world.leaves(env.instrs)
    verbs = [world.VERBS[type(leaf)] for leaf in tree]
    candidates = [[list(d.obj_set) for d in world.leaf_descs(leaf)] for leaf in tree]
    locs = [[d.loc for d in world.leaf_descs(leaf)] for leaf in tree]
    layout, mission = world.layout_hash(env), env.mission
    n = len(tree)
    key = [cfg.seed, seed, zlib.crc32(level.name.encode())]
    held_out = cfg.split(split).held_out
    words = Draw(np.random.default_rng([*key, LANGUAGE_STREAM]), held_out)
    speaker = language.speaker(words) if cfg.language == "grammar" else language.TEMPLATE
    speaker_forms = words.take()
    looks = Draw(np.random.default_rng([*key, LOOK_STREAM]), held_out)
    look = draw_look(looks) if cfg.looks == "varied" else PLAIN

    targets: list[list | None] = [None] * n
    snapshots: dict[int, dict] = {}
    end_pose: dict[int, tuple] = {}
    frames = [world.frame(env, cfg.tile_size, look)]
    low_actions: list[dict] = []
    bot = BabyAIBot(env)  # must be built right after reset
    k = _advance(env, verbs, candidates, targets, 0, snapshots, end_pose, objects)
    while k < n:
        if len(low_actions) >= 4 * env.max_steps:
            raise Rejected(f"the bot did not finish in {len(low_actions)} steps")
        try:
            action = int(bot.replan())
        except (AssertionError, RecursionError, TypeError, IndexError) as exc:  # the bot's own
            raise Rejected(f"the bot failed: {type(exc).__name__}: {exc}") from exc
        low_actions.append(_low_action(env, action, k, ids))
        env.step(action)
        frames.append(world.frame(env, cfg.tile_size, look))
        k = _advance(env, verbs, candidates, targets, k, snapshots, end_pose, objects)
    lengths = np.bincount([a["high_idx"] for a in low_actions], minlength=n)
    if not lengths.any():
        raise Rejected("every subgoal was satisfied at reset")

    rng = np.random.default_rng(key)
    shown, full, ambiguous, qa, necessary, target_ids, forms = [], [], [], [], [], [], []
    for k in range(n):
        draw = rng.random()  # one draw per subgoal, used or not, so the stream stays aligned
        objs = targets[k]
        target_ids.append([ids[id(o)] for o in objs])
        snap = snapshots.get(k)
        described = [(o.type, o.color, loc) for o, loc in zip(objs, locs[k])]
        full.append(language.template_instruction(verbs[k], described))
        if snap is None:  # satisfied when reached: no episode, but keep the subgoal's text
            ambiguous.append(False)
            qa.append({})
            necessary.append([])
        else:
            crowded = [_distractors(snap, ids[id(o)], o.type) > 0 for o in objs]
            vague = any(crowded) and draw < cfg.ambiguity
            if vague:  # the crowded objects lose their colour and location words
                described = [
                    (t, None, None) if c else (t, col, loc)
                    for (t, col, loc), c in zip(described, crowded)
                ]
            ambiguous.append(vague)
            qa.append(_answers(snap, objs, ids, end_pose[k], speaker))
            necessary.append(_necessary(snap, objs, ids, vague, crowded))
        if cfg.language == "grammar":
            shown.append(language.instruction(verbs[k], described, k, words, cfg.noise, cfg.typos))
            forms.append(words.take())
        else:
            shown.append(language.template_instruction(verbs[k], described))

    task_id = f"{level.name}-{seed:07d}"
    qa_suffix = [_qa_text(entry) for entry in qa]
    traj = {
        "task_id": task_id,
        "task_type": level.name,
        "scene": {
            "level": level.describe(),
            "seed": seed,
            "layout": layout,
            "frame_size": cfg.frame_size,
            "max_steps": cfg.max_steps,
            "max_fails": cfg.max_fails,
            "minigrid_version": metadata.version("minigrid"),
        },
        "plan": {
            "high_pddl": [
                _high_pddl(k, verbs[k], objs, target_ids[k]) for k, objs in enumerate(targets)
            ],
            "low_actions": low_actions,
        },
        "images": [
            {
                "low_idx": i,
                "high_idx": low_actions[min(i, len(low_actions) - 1)]["high_idx"],
                "image_name": f"{i:09d}.png",
            }
            for i in range(len(frames))
        ],
        "turk_annotations": {
            "anns": [
                {"task_desc": mission, "high_descs": shown, "votes": []},
                {
                    "task_desc": mission,
                    "high_descs": [s + q for s, q in zip(shown, qa_suffix)],
                    "votes": [],
                },
            ]
        },
        "qa": qa,
        "necessary": necessary,
        "dialgrid": {
            "split": split,
            "verbs": verbs,
            "targets": target_ids,
            "full_descs": full,
            "ambiguous": ambiguous,
            "start_pose": [
                list(snapshots[k]["pose"]) if k in snapshots else None for k in range(n)
            ],
            "end_pose": [list(end_pose[k]) if k in end_pose else None for k in range(n)],
        },
    }
    if cfg.language == "grammar":  # what the online oracle says, and how much was held out
        traj["dialgrid"].update(
            speaker=speaker.to_dict(), speaker_forms=speaker_forms, instruction_forms=forms
        )
    if cfg.looks == "varied":
        traj["dialgrid"].update(look=look.to_dict(), look_forms=looks.take())
    return traj, np.stack(frames)


def _advance(env, verbs, candidates, targets, k, snapshots, end_pose, objects) -> int:
    """Latch every subgoal whose check now holds; return the first one still open."""
    for i, verb in enumerate(verbs):
        if targets[i] is None:
            targets[i] = _satisfied_by(env, verb, candidates[i])
    start = k
    while k < len(verbs) and targets[k] is not None:
        if k in snapshots:
            end_pose[k] = world.pose(env)
        k += 1
    if k < len(verbs) and (k != start or k not in snapshots):
        snapshots[k] = _snapshot(env, objects)
    return k


def _satisfied_by(env, verb: str, candidates: list[list]) -> list | None:
    """The specific object(s) that satisfy the subgoal now, or None."""
    if verb == "putnext":
        for moved in candidates[0]:
            for fixed in candidates[1]:
                if fixed is not moved and world.satisfied(env, verb, [moved, fixed]):
                    return [moved, fixed]
        return None
    for obj in candidates[0]:
        if world.satisfied(env, verb, [obj]):
            return [obj]
    return None


def _snapshot(env, objects: dict[str, Any]) -> dict:
    """What the oracle needs about the state at a subgoal's start."""
    _, vis = env.gen_obs_grid()
    snap = {"pose": world.pose(env), "objects": {}}
    for oid, obj in objects.items():
        pos = world.position(env, obj)
        seen = True if pos is None else _visible(env, vis, pos)
        state = None
        if obj.type == "door":
            state = "locked" if obj.is_locked else "open" if obj.is_open else "closed"
        room = world.room_phrase(env, pos) if pos is not None else None
        snap["objects"][oid] = (obj.type, obj.color, pos, seen, state, room)
    return snap


def _visible(env, vis, pos) -> bool:
    coords = env.relative_coords(*pos)
    return coords is not None and bool(vis[coords[0], coords[1]])


def _distractors(snap: dict, target_id: str, obj_type: str) -> int:
    return sum(1 for oid, o in snap["objects"].items() if o[0] == obj_type and oid != target_id)


def _answers(snap: dict, objs: list, ids: dict, goal: tuple, speaker: Speaker) -> dict:
    location, appearance = {}, {}
    for obj in objs:
        oid = ids[id(obj)]
        kind, color, pos, _, state, room = snap["objects"][oid]
        if kind in location:  # put-next on two of a type: the answer is about the moved one
            continue
        location[kind] = oracle.location_answer(snap["pose"], kind, color, pos, room, speaker)
        appearance[kind] = oracle.appearance_answer(kind, color, state, speaker)
    return {
        "location": location,
        "appearance": appearance,
        "direction": oracle.direction_answer(snap["pose"], goal, speaker),
    }


def _necessary(snap: dict, objs: list, ids: dict, vague: bool, crowded: list[bool]) -> list:
    labels = []
    for obj, c in zip(objs, crowded):
        kind, color, _, seen, _, _ = snap["objects"][ids[id(obj)]]
        same = [o for o in snap["objects"].values() if o[0] == kind]
        matches = len(same) if vague and c else sum(1 for o in same if o[1] == color)
        if matches > 1:
            labels.append({"type": "appearance", "noun": kind})
        if not seen:
            labels.append({"type": "location", "noun": kind})
    unique = {(d["type"], d["noun"]): d for d in labels}
    return list(unique.values())


def _qa_text(entry: dict) -> str:
    """DialFRED's appended form: ' <<loc>> ball <<ans>> the answer' (lowercased there too)."""
    parts = [
        f" <<loc>> {noun} <<ans>> {text.lower()}"
        for noun, text in entry.get("location", {}).items()
    ]
    parts += [
        f" <<app>> {noun} <<ans>> {text.lower()}"
        for noun, text in entry.get("appearance", {}).items()
    ]
    if "direction" in entry:
        parts.append(f" <<dir>> {entry['direction'].lower()}")
    return "".join(parts)


def _low_action(env, action: int, k: int, ids: dict) -> dict:
    obj = None
    if action in (world.PICKUP, world.TOGGLE):
        obj = env.grid.get(*env.front_pos)
    elif action == world.DROP:
        obj = env.carrying
    api: dict[str, Any] = {"action": env.actions(action).name}
    args: dict[str, Any] = {}
    if obj is not None and id(obj) in ids:
        api["objectId"] = ids[id(obj)]
        args["object"] = obj.type
    return {
        "api_action": api,
        "discrete_action": {"action": world.ACTIONS[action], "args": args},
        "high_idx": k,
    }


def _high_pddl(k: int, verb: str, objs: list, target_ids: list[str]) -> dict:
    kinds = [o.type for o in objs]
    args = [[kinds[0]]] if verb != "putnext" else [[kinds[0]], kinds]
    actions = HIGH_VERBS[verb]
    return {
        "high_idx": k,
        "discrete_action": {
            "action": actions,
            "parameter": [{"action": a, "args": arg} for a, arg in zip(actions, args)],
        },
        "planner_action": {"action": verb, "objectIds": target_ids},
    }
