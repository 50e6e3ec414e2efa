"""The fields of a trajectory that dialgrid's environment replays, checked when a split loads.

`traj.read_trajectory` checks what every task reads (the plan, the annotations, the QA); the
scene is a task's own. dialgrid replays its level, seed, targets and end poses, so a value of
the wrong kind there is reported with the file and the field (the trajectory is skipped, as
the loader skips any malformed one), not met later as a bare ValueError inside an evaluation.

>>> from benchmarks.tasks.traj import TrajFormatError
>>> try:
...     check_scene({"level": {"name": "GoToLocal", "env_id": "BabyAI-GoToLocal-v0",
...                  "kwargs": {}}, "seed": "one"}, 0, None)
... except TrajFormatError as exc:
...     print(exc.field, exc.problem)
scene.seed must be int, got str
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from benchmarks.tasks.traj import Fields

OPTIONAL_INTS = ("frame_size", "max_steps", "max_fails")  # read with defaults when absent
OPTIONAL_DICTS = ("speaker", "look")  # the phrasing and the look; absent: the originals'


def check_scene(scene: dict[str, Any], subgoals: int, path: Path | None) -> None:
    """Raise `TrajFormatError` naming the file and the field if a field dialgrid's environment
    reads is missing or of the wrong kind, or if a per-subgoal list is of the wrong length."""
    field = Fields(path)
    level = field.get(scene, "level", dict, "scene.")
    field.get(level, "name", str, "scene.level.")
    field.get(level, "env_id", (str, type(None)), "scene.level.")  # None: a level of our own
    field.get(level, "kwargs", dict, "scene.level.")
    field.get(scene, "seed", int, "scene.")
    for key in OPTIONAL_INTS:
        if key in scene:
            value = field.get(scene, key, int, "scene.")
            if value < 1:
                raise field.error(f"scene.{key}", f"must be >= 1, got {value}")
    for key in OPTIONAL_DICTS:
        if scene.get(key) is not None:
            field.get(scene, key, dict, "dialgrid.")
    # end_pose None: a subgoal that is not an episode of its own (no pose to reach)
    for key, kind in (("verbs", str), ("targets", list), ("end_pose", (list, type(None)))):
        if subgoals == 0 and key not in scene:
            continue  # a test file without a plan has nothing to replay
        values = field.get(scene, key, list, "dialgrid.")
        if len(values) != subgoals:
            raise field.error(
                f"dialgrid.{key}", f"has {len(values)} entries for {subgoals} subgoals"
            )
        for k, value in enumerate(values):
            field.check(value, kind, f"dialgrid.{key}[{k}]")
    for k, ids in enumerate(scene.get("targets", ())):
        for i, oid in enumerate(ids):
            field.check(oid, str, f"dialgrid.targets[{k}][{i}]")
    for k, pose in enumerate(scene.get("end_pose", ())):
        if pose is None:
            continue
        if len(pose) != 3:
            raise field.error(f"dialgrid.end_pose[{k}]", f"must be [x, y, direction], got {pose}")
        for i, v in enumerate(pose):
            field.check(v, int, f"dialgrid.end_pose[{k}][{i}]")
