"""Read one `traj_data.json` in any of its three shapes into a `Trajectory`.

- ALFRED json_2.1.0: `plan.high_pddl` (ending in a NoOp), `plan.low_actions`, `images`, and
  `turk_annotations.anns[a].high_descs`, one per subgoal.
- DialFRED's augmented files: the same, with `high_pddl[k].discrete_action.action` a list of verbs
  and the QA appended to `anns[t>0].high_descs` as ` <<loc>> obj <<ans>> text` (and <<app>>,
  <<dir>>). Our generator writes this shape, with the QA also stored structured in `qa`.
- Test files without a plan: DialFRED's challenge test set (`NNNN.json`, only `scene` and
  `turk_annotations`, the file's stem its id) and ALFRED's `tests_seen` / `tests_unseen`
  (`traj_data.json` with a `task_id`).

Any schema break raises `TrajFormatError` naming the file and the field.

>>> t = parse_trajectory({"turk_annotations": {"anns": [
...     {"task_desc": "Tidy up.", "high_descs": ["Go to the sink. ", "Pick up the mug. "]}]}},
...     path=Path("testset/0042.json"))
>>> t.task_id, t.source, [s.instruction for s in t.subgoals]
('0042', 'dialfred-test', ['Go to the sink.', 'Pick up the mug.'])
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from benchmarks.tasks.episodes import QUESTION_TYPES, Answer, LowAction, Subgoal, Trajectory

QA_MARK = re.compile(r"\s*<<(loc|app|dir)>>\s*")
QA_CODES = {"loc": "location", "app": "appearance", "dir": "direction"}


class TrajFormatError(ValueError):
    """A `traj_data.json` that breaks the schema: names the file and the field."""

    def __init__(self, path: str | Path | None, field: str, problem: str) -> None:
        self.path, self.field, self.problem = path, field, problem
        super().__init__(f"{path or '<traj_data>'}: field {field!r}: {problem}")


def read_trajectory(path: str | Path, split: str = "", annotation: int = 0) -> Trajectory:
    """Read and check one file; frames are found beside it (frames.npz or raw_images/)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajFormatError(path, "<file>", f"cannot be read: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise TrajFormatError(path, "<file>", f"is not valid JSON (truncated?): {exc}") from exc
    frames = path.parent / "frames.npz"
    if not frames.exists():
        frames = path.parent / "raw_images"
    return parse_trajectory(
        data, split, annotation, path=path, frames_path=frames if frames.exists() else None
    )


def parse_trajectory(
    data: Any,
    split: str = "",
    annotation: int = 0,
    *,
    path: Path | None = None,
    frames_path: Path | None = None,
) -> Trajectory:
    """Turn a decoded `traj_data.json` into a `Trajectory`, checking every field it reads."""
    field = Fields(path)
    if not isinstance(data, dict):
        raise field.error("<root>", f"must be an object, got {type(data).__name__}")
    if "task_id" in data or path is None or path.name == "traj_data.json":
        task_id = field.get(data, "task_id", str)
    else:  # a DialFRED challenge test file: named by its task's number, with no id inside
        task_id = path.stem
    anns = field.get(field.get(data, "turk_annotations", dict), "anns", list, "turk_annotations.")
    if not anns:
        raise field.error("turk_annotations.anns", "is empty")
    if not 0 <= annotation < len(anns):
        raise field.error("turk_annotations.anns", f"has no annotation {annotation}")
    ann = field.check(anns[annotation], dict, f"turk_annotations.anns[{annotation}]")
    descs = _strings(field, ann, "high_descs", f"turk_annotations.anns[{annotation}].")
    goal = field.check(
        ann.get("task_desc", ""), str, f"turk_annotations.anns[{annotation}].task_desc"
    )
    qa = _appended_qa(field, anns, len(descs))
    shown = [QA_MARK.split(d, maxsplit=1)[0].strip() for d in descs]
    scene = field.check(data.get("scene", {}), dict, "scene")
    if "dialgrid" in data:
        scene = {**scene, **field.check(data["dialgrid"], dict, "dialgrid")}
    if "plan" not in data:
        subgoals = tuple(
            Subgoal(k, text, (), (), answers=tuple(qa.get(k, ()))) for k, text in enumerate(shown)
        )
        source = "alfred-test" if "task_id" in data else "dialfred-test"
        return Trajectory(task_id, split, source, goal, subgoals, path=path, scene=scene)

    plan = field.get(data, "plan", dict)
    high = field.get(plan, "high_pddl", list, "plan.")
    if high and _verb(field, high[-1], len(high) - 1)[0] == ("NoOp",):
        high = high[:-1]  # ALFRED's end marker, not a subgoal
    if len(high) != len(descs):
        raise field.error(
            "plan.high_pddl",
            f"has {len(high)} subgoals but turk_annotations.anns[{annotation}].high_descs has "
            f"{len(descs)}",
        )
    structured = data.get("qa")
    labels = data.get("necessary")
    subgoals = []
    for k, entry in enumerate(high):
        verbs, nouns = _verb(field, entry, k)
        answers = tuple(qa.get(k, ()))
        if structured is not None:
            answers = _structured_qa(field, structured, k)
        necessary = _necessary(field, labels, k) if labels is not None else ()
        flags = field.check(scene.get("ambiguous", [False] * len(high)), list, "dialgrid.ambiguous")
        if len(flags) != len(high):
            raise field.error(
                "dialgrid.ambiguous", f"has {len(flags)} flags for {len(high)} subgoals"
            )
        ambiguous = bool(flags[k])
        subgoals.append(Subgoal(k, shown[k], verbs, nouns, answers, necessary, ambiguous))
    lows = field.get(plan, "low_actions", list, "plan.")
    low_actions = tuple(_low_action(field, a, j, len(high)) for j, a in enumerate(lows))
    images = field.check(data.get("images", []), list, "images")
    image_actions, image_names = [], []
    for i, img in enumerate(images):
        img = field.check(img, dict, f"images[{i}]")
        low_idx = field.get(img, "low_idx", int, f"images[{i}].")
        if not 0 <= low_idx <= len(low_actions):
            raise field.error(f"images[{i}].low_idx", f"{low_idx} is not an action index")
        image_actions.append(low_idx)
        name = img.get("image_name", f"{i:09d}.png")
        image_names.append(field.check(name, str, f"images[{i}].image_name"))
    source = (
        "dialgrid" if "dialgrid" in data else ("dialfred" if qa or _is_dialfred(high) else "alfred")
    )
    return Trajectory(
        task_id,
        split,
        source,
        goal,
        tuple(subgoals),
        low_actions,
        tuple(image_actions),
        path=path,
        frames_path=frames_path,
        image_names=tuple(image_names),
        scene=scene,
    )


class Fields:
    """Typed field access whose errors name the file and the dotted field."""

    def __init__(self, path: Path | None) -> None:
        self.path = path

    def error(self, name: str, problem: str) -> TrajFormatError:
        return TrajFormatError(self.path, name, problem)

    def check(self, value: Any, kind: type | tuple[type, ...], name: str) -> Any:
        if kind is int and isinstance(value, bool) or not isinstance(value, kind):
            kinds = kind if isinstance(kind, tuple) else (kind,)
            wanted = " or ".join(k.__name__ for k in kinds)
            raise self.error(name, f"must be {wanted}, got {type(value).__name__}")
        return value

    def get(self, obj: dict, key: str, kind: type | tuple[type, ...], prefix: str = "") -> Any:
        if key not in obj:
            raise self.error(prefix + key, "is missing")
        return self.check(obj[key], kind, prefix + key)


def _strings(field: Fields, obj: dict, key: str, prefix: str) -> list[str]:
    values = field.get(obj, key, list, prefix)
    for i, v in enumerate(values):
        field.check(v, str, f"{prefix}{key}[{i}]")
    return values


def _verb(field: Fields, entry: Any, k: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
    name = f"plan.high_pddl[{k}].discrete_action"
    entry = field.check(entry, dict, f"plan.high_pddl[{k}]")
    action = field.get(entry, "discrete_action", dict, f"plan.high_pddl[{k}].")
    verbs = field.get(action, "action", (str, list), name + ".")
    if isinstance(verbs, str):  # ALFRED: one verb and its args
        args = field.check(action.get("args", []), list, name + ".args")
        return (verbs,), tuple(str(a) for a in args)
    for i, verb in enumerate(verbs):
        field.check(verb, str, f"{name}.action[{i}]")
    params = field.check(action.get("parameter", []), list, name + ".parameter")  # DialFRED
    nouns = []
    for i, p in enumerate(params):
        p = field.check(p, dict, f"{name}.parameter[{i}]")
        nouns += [str(a) for a in field.check(p.get("args", []), list, f"{name}.parameter[{i}]")]
    return tuple(str(v) for v in verbs), tuple(dict.fromkeys(nouns))


def _is_dialfred(high: list) -> bool:
    return any(isinstance(h["discrete_action"]["action"], list) for h in high)


def _low_action(field: Fields, a: Any, j: int, n_subgoals: int) -> LowAction:
    a = field.check(a, dict, f"plan.low_actions[{j}]")
    action = field.get(a, "discrete_action", dict, f"plan.low_actions[{j}].")
    name = field.get(action, "action", str, f"plan.low_actions[{j}].discrete_action.")
    high_idx = field.get(a, "high_idx", int, f"plan.low_actions[{j}].")
    if not 0 <= high_idx < max(n_subgoals, 1):
        raise field.error(
            f"plan.low_actions[{j}].high_idx", f"{high_idx} is not a subgoal (0..{n_subgoals - 1})"
        )
    api = a.get("api_action")
    object_id = api.get("objectId") if isinstance(api, dict) else None
    obj = str(object_id).split("|")[0].lower() if object_id else None  # "Mug|+01.1|..." -> mug
    return LowAction(name, high_idx, obj)


def _appended_qa(field: Fields, anns: list, n: int) -> dict[int, list[Answer]]:
    """DialFRED's QA, appended to the high_descs of annotations 1.. as <<loc>> obj <<ans>> text."""
    found: dict[int, dict[tuple, Answer]] = {}
    for t, ann in enumerate(anns):
        if not isinstance(ann, dict) or not isinstance(ann.get("high_descs"), list):
            raise field.error(f"turk_annotations.anns[{t}].high_descs", "is missing or not a list")
        for k, desc in enumerate(ann["high_descs"][:n]):
            parts = QA_MARK.split(str(desc))
            for code, body in zip(parts[1::2], parts[2::2]):
                qtype = QA_CODES[code]
                if qtype == "direction":
                    noun, text = None, body.replace("<<ans>>", "").strip()
                else:
                    noun, sep, text = body.partition("<<ans>>")
                    if not sep:
                        raise field.error(
                            f"turk_annotations.anns[{t}].high_descs[{k}]",
                            f"<<{code}>> has no <<ans>>",
                        )
                    noun, text = noun.strip(), text.strip()
                found.setdefault(k, {})[(qtype, noun)] = Answer(qtype, noun, text)
    return {k: list(v.values()) for k, v in found.items()}


def _structured_qa(field: Fields, qa: Any, k: int) -> tuple[Answer, ...]:
    """Our generator's `qa[k] = {"location": {noun: text}, "appearance": {...}, "direction": s}`."""
    qa = field.check(qa, list, "qa")
    if k >= len(qa):
        raise field.error("qa", f"has no entry for subgoal {k}")
    entry = field.check(qa[k], dict, f"qa[{k}]")
    answers = []
    for qtype in QUESTION_TYPES:
        if qtype not in entry:
            continue
        if qtype == "direction":
            answers.append(
                Answer(qtype, None, field.check(entry[qtype], str, f"qa[{k}].direction"))
            )
            continue
        for noun, text in field.check(entry[qtype], dict, f"qa[{k}].{qtype}").items():
            answers.append(Answer(qtype, noun, field.check(text, str, f"qa[{k}].{qtype}.{noun}")))
    return tuple(answers)


def _necessary(field: Fields, labels: Any, k: int) -> tuple[tuple[str, str | None], ...]:
    labels = field.check(labels, list, "necessary")
    if k >= len(labels):
        raise field.error("necessary", f"has no entry for subgoal {k}")
    out = []
    for i, item in enumerate(field.check(labels[k], list, f"necessary[{k}]")):
        item = field.check(item, dict, f"necessary[{k}][{i}]")
        qtype = field.get(item, "type", str, f"necessary[{k}][{i}].")
        if qtype not in QUESTION_TYPES:
            raise field.error(
                f"necessary[{k}][{i}].type", f"{qtype!r} is not one of {QUESTION_TYPES}"
            )
        noun = item.get("noun")
        if noun is not None:
            field.check(noun, str, f"necessary[{k}][{i}].noun")
        out.append((qtype, noun))
    return tuple(out)
