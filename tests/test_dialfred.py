"""The DialFRED/ALFRED loader on hand-written fixtures in the three shapes, and bad files."""

import json

import numpy as np
import pytest
from PIL import Image

from benchmarks.tasks import TrajFormatError, create_task, load_split, read_trajectory


def _alfred(task_id, floor_plan="FloorPlan7"):
    """ALFRED json_2.1.0: two subgoals and the NoOp, three low actions, four images."""
    return {
        "task_id": task_id,
        "task_type": "pick_and_place_simple",
        "scene": {"floor_plan": floor_plan, "scene_num": 7},
        "plan": {
            "high_pddl": [
                {"high_idx": 0, "discrete_action": {"action": "GotoLocation", "args": ["table"]}},
                {"high_idx": 1, "discrete_action": {"action": "PickupObject", "args": ["cup"]}},
                {"high_idx": 2, "discrete_action": {"action": "NoOp", "args": []}},
            ],
            "low_actions": [
                {
                    "api_action": {"action": "MoveAhead"},
                    "high_idx": 0,
                    "discrete_action": {"action": "MoveAhead_25", "args": {}},
                },
                {
                    "api_action": {"action": "RotateLeft"},
                    "high_idx": 0,
                    "discrete_action": {"action": "RotateLeft_90", "args": {}},
                },
                {
                    "api_action": {
                        "action": "PickupObject",
                        "objectId": "Cup|+01.00|+00.90|-00.50",
                    },
                    "high_idx": 1,
                    "discrete_action": {"action": "PickupObject", "args": {}},
                },
            ],
        },
        "images": [
            {"low_idx": low, "high_idx": h, "image_name": f"{i:09d}.png"}
            for i, (low, h) in enumerate([(0, 0), (1, 0), (2, 1), (2, 1)])
        ],
        "turk_annotations": {
            "anns": [
                {
                    "task_desc": "Move a cup.",
                    "high_descs": ["Walk to the table. ", "Take the cup. "],
                    "votes": [1],
                },
                {"task_desc": "Cup moving.", "high_descs": ["Go to the table.", "Grab the cup."]},
            ]
        },
    }


def _dialfred(task_id):
    """DialFRED's augmented shape: verb lists, and QA appended to annotations 1.."""
    data = _alfred(task_id, "FloorPlan8")
    data["plan"]["high_pddl"][1]["discrete_action"] = {
        "action": ["PickupObject", "GotoLocation"],
        "parameter": [
            {"action": "PickupObject", "args": ["cup"]},
            {"action": "GotoLocation", "args": ["sink"]},
        ],
    }
    data["turk_annotations"]["anns"] = [
        {"task_desc": "", "high_descs": ["Go to the table. ", "Pick up the cup, go to the sink. "]},
        {
            "task_desc": "",
            "high_descs": [
                "go to the table. <<dir>> you should turn left.",
                "pick up the cup, go to the sink. <<loc>> cup <<ans>> the cup is to your left "
                "on the table. <<app>> cup <<ans>> the cup is white and made of ceramic.",
            ],
        },
    ]
    return data


def _challenge():
    """A DialFRED challenge test file as released (`testset/NNNN.json`): `scene` and
    `turk_annotations` alone, no `task_id`, no plan."""
    return {
        "scene": {
            "color_to_object_type": {"(12, 34, 56)": {"objectType": "Tomato"}},
            "dirty_and_empty": False,
            "floor_plan": "FloorPlan9",
            "init_action": {"action": "TeleportFull", "x": 1.0, "y": 0.9, "z": -1.5},
            "object_poses": [{"objectName": "Tomato_1", "position": {"x": 0, "y": 1, "z": 0}}],
            "object_toggles": [],
            "random_seed": 1234,
            "scene_num": 9,
        },
        "turk_annotations": {
            "anns": [
                {"task_desc": "Chill a tomato.", "high_descs": ["Take the tomato. ", "Cool it. "]}
            ]
        },
    }


def _alfred_test(task_id):
    """ALFRED's tests_seen / tests_unseen traj_data.json: a task_id, the scene, the language."""
    return {k: v for k, v in _alfred(task_id, "FloorPlan10").items() if k != "plan"}


def _write(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(data if isinstance(data, str) else json.dumps(data))


@pytest.fixture
def root(tmp_path):
    for i in range(4):
        _write(
            tmp_path / "valid_unseen" / f"task{i}" / "trial" / "traj_data.json",
            _alfred(f"trial_{i}", floor_plan=f"FloorPlan{i}"),
        )
    trial = tmp_path / "train" / "look_at-Cup" / "trial_A"
    _write(trial / "traj_data.json", _alfred("trial_A"))
    (trial / "raw_images").mkdir()
    for i in range(4):
        Image.fromarray(np.full((6, 8, 3), 40 * i, np.uint8)).save(
            trial / "raw_images" / f"{i:09d}.jpg"
        )
    _write(tmp_path / "train" / "aug" / "trial_B" / "traj_data.json", _dialfred("trial_B"))
    _write(tmp_path / "testset" / "0007.json", _challenge())
    _write(tmp_path / "tests_unseen" / "t" / "trial_T" / "traj_data.json", _alfred_test("trial_T"))
    return tmp_path


def test_alfred_shape(root):
    t = read_trajectory(root / "train" / "look_at-Cup" / "trial_A" / "traj_data.json", "train")
    assert t.source == "alfred" and t.task_id == "trial_A" and t.goal == "Move a cup."
    assert [s.instruction for s in t.subgoals] == ["Walk to the table.", "Take the cup."]
    assert [s.nouns for s in t.subgoals] == [("table",), ("cup",)]  # the NoOp is not a subgoal
    assert [(a.action, a.high_idx, a.object) for a in t.low_actions] == [
        ("MoveAhead_25", 0, None),
        ("RotateLeft_90", 0, None),
        ("PickupObject", 1, "cup"),
    ]
    assert [(e.key, e.expert_length) for e in t.episodes()] == [("trial_A:0", 2), ("trial_A:1", 1)]
    frames = t.frames()
    assert frames.shape == (4, 6, 8, 3) and abs(int(frames[3].mean()) - 120) <= 2
    other = read_trajectory(t.path, annotation=1)
    assert other.subgoals[1].instruction == "Grab the cup."


def test_dialfred_augmented_shape(root):
    t = read_trajectory(root / "train" / "aug" / "trial_B" / "traj_data.json")
    assert t.source == "dialfred"
    assert t.subgoals[1].verbs == ("PickupObject", "GotoLocation")
    assert t.subgoals[1].nouns == ("cup", "sink")
    assert t.subgoals[0].answer("direction") == "you should turn left."
    assert t.subgoals[1].answer("location", "cup") == "the cup is to your left on the table."
    assert t.subgoals[1].answer("appearance", "cup") == "the cup is white and made of ceramic."
    assert t.subgoals[1].answer("appearance", "sink") is None  # never asked: no stored answer


def test_challenge_test_files_load_named_by_their_stem(root):
    result = load_split(root, "testset")
    assert not result.errors, result.report()
    (t,) = result.trajectories
    assert (t.task_id, t.source, t.goal) == ("0007", "dialfred-test", "Chill a tomato.")
    assert not t.low_actions and t.scene["scene_num"] == 9
    assert [e.key for e in t.episodes()] == ["0007:0", "0007:1"]
    assert [e.subgoal.instruction for e in t.episodes()] == ["Take the tomato.", "Cool it."]
    with pytest.raises(FileNotFoundError, match="has no frames"):
        t.frames()


def test_alfred_test_files_are_alfred_not_dialfred(root):
    (t,) = load_split(root, "tests_unseen").trajectories
    assert (t.task_id, t.source) == ("trial_T", "alfred-test") and not t.low_actions


BROKEN = {
    "truncated.json": (lambda d: json.dumps(d)[:200], "<file>", "not valid JSON"),
    "no_anns.json": (lambda d: {**d, "turk_annotations": {}}, "turk_annotations.anns", "missing"),
    "bad_high_idx.json": (
        lambda d: {
            **d,
            "plan": {**d["plan"], "low_actions": [{**d["plan"]["low_actions"][0], "high_idx": 7}]},
        },
        "plan.low_actions[0].high_idx",
        "not a subgoal",
    ),
    "count.json": (
        lambda d: {**d, "turk_annotations": {"anns": [{"high_descs": ["only one"]}]}},
        "plan.high_pddl",
        "2 subgoals but",
    ),
    "wrong_type.json": (
        lambda d: {**d, "images": [{"low_idx": "0"}]},
        "images[0].low_idx",
        "must be int",
    ),
    "scene_not_object.json": (lambda d: {**d, "scene": "FloorPlan7"}, "scene", "must be dict"),
    "action_not_string.json": (
        lambda d: _with_action(d, 7),
        "plan.high_pddl[0].discrete_action.action",
        "must be str or list, got int",
    ),
    "verb_not_string.json": (
        lambda d: _with_action(d, ["GotoLocation", None]),
        "plan.high_pddl[0].discrete_action.action[1]",
        "must be str, got NoneType",
    ),
    "no_task_id.json": (
        lambda d: {k: v for k, v in d.items() if k != "task_id"},
        "task_id",
        "is missing",
    ),
}


def _with_action(data, action):
    """`data` with its first subgoal's high-level action replaced."""
    high = [dict(h) for h in data["plan"]["high_pddl"]]
    high[0] = {**high[0], "discrete_action": {"action": action, "args": ["table"]}}
    return {**data, "plan": {**data["plan"], "high_pddl": high}}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_bad_file_names_file_and_field(tmp_path, name):
    make, field, problem = BROKEN[name]
    path = tmp_path / name.removesuffix(".json") / "traj_data.json"  # as ALFRED names them
    _write(path, make(_alfred("x")))
    with pytest.raises(TrajFormatError, match=problem) as info:
        read_trajectory(path)
    assert info.value.field == field and str(path) in str(info.value)


def test_bad_files_are_reported_and_the_rest_loads(root):
    for name, (make, _, _) in BROKEN.items():
        _write(
            root / "valid_unseen" / "bad" / name.removesuffix(".json") / "traj_data.json",
            make(_alfred("x")),
        )
    result = load_split(root, "valid_unseen")
    assert len(result.trajectories) == 4
    assert len(result.errors) == len(BROKEN)
    report = result.report()
    assert f"4 trajectories loaded, {len(BROKEN)} skipped" in report
    assert all(name.removesuffix(".json") in report for name in BROKEN)


def test_pseudo_splits_halve_valid_unseen_by_layout(root):
    halves = [load_split(root, s).trajectories for s in ("pseudo_valid", "pseudo_test")]
    plans = [{t.scene["floor_plan"] for t in h} for h in halves]
    assert not plans[0] & plans[1]
    assert sum(len(h) for h in halves) == 4


def test_dialfred_task_has_a_documented_seam():
    task = create_task("dialfred")
    with pytest.raises(NotImplementedError, match="AI2-THOR"):
        task.make_env()
    with pytest.raises(NotImplementedError, match="does not generate"):
        task.generate("quick", "/nowhere")
    assert "PickupObject" in task.actions
