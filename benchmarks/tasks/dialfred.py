"""Real DialFRED / ALFRED data: loaded through the same schema reader as dialgrid's.

Point it at a folder holding `<split>/**/traj_data.json` (ALFRED json_2.1.0 or DialFRED's
augmented files) or the challenge test JSONs. Online evaluation needs AI2-THOR, which cannot be
installed here: an adapter implements `benchmarks.tasks.base.SubgoalEnv` (reset to a subgoal by
restoring `scene` and replaying `plan.low_actions`, step, ask) and is passed as
`DialFredTask(env_factory=...)`, or registered by a plugin as a task of its own.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from benchmarks.tasks.base import SubgoalEnv, Task, TaskUnsupportedError
from benchmarks.tasks.hookspecs import hookimpl

# ALFRED's low-level action vocabulary (E.T.'s, with the stop token)
ALFRED_ACTIONS = (
    "LookDown_15",
    "LookUp_15",
    "RotateLeft_90",
    "RotateRight_90",
    "MoveAhead_25",
    "PickupObject",
    "PutObject",
    "OpenObject",
    "CloseObject",
    "ToggleObjectOn",
    "ToggleObjectOff",
    "SliceObject",
    "<<stop>>",
)


class DialFredTask(Task):
    name = "dialfred"
    description = "real DialFRED/ALFRED traj_data.json (bring your own data; THOR adapter seam)"
    actions = ALFRED_ACTIONS

    def __init__(self, env_factory: Callable[..., SubgoalEnv] | None = None) -> None:
        self.env_factory = env_factory

    def make_env(self, **options: Any) -> SubgoalEnv:
        if self.env_factory is None:
            raise TaskUnsupportedError(
                "task 'dialfred' has no online environment here: AI2-THOR is not installed. "
                "Offline training and evaluation on its data work; for online evaluation pass "
                "DialFredTask(env_factory=...) an AI2-THOR adapter implementing "
                "benchmarks.tasks.base.SubgoalEnv"
            )
        return self.env_factory(**options)


@hookimpl
def register_tasks(register):
    register("dialfred", DialFredTask, description=DialFredTask.description)
