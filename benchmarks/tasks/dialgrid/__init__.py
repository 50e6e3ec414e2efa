"""dialgrid: the built-in DialFRED-style task on BabyAI levels (minigrid), registered as a plugin.

>>> task = DialGridTask()
>>> task.actions[:3]
('RotateLeft_90', 'RotateRight_90', 'MoveAhead_25')
>>> task.presets
('quick', 'quick-template', 'quick-large-unseen', 'standard', 'tiny')
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from benchmarks.tasks.base import Task
from benchmarks.tasks.dataset import LoadResult, load_split
from benchmarks.tasks.hookspecs import hookimpl
from benchmarks.tasks.traj import TrajFormatError


class DialGridTask(Task):
    name = "dialgrid"
    description = "DialFRED-style subgoal episodes with an oracle, on BabyAI levels (built in)"
    presets = (
        "quick",
        "quick-template",
        "quick-large-unseen",
        "standard",
        "tiny",
    )  # dialgrid.config.PRESETS' names (a test checks)

    def __init__(self) -> None:
        from benchmarks.tasks.dialgrid.world import ACTIONS, OBJECTS

        self.actions, self.objects = ACTIONS, OBJECTS

    def config(self, preset: str, **overrides: Any):
        from benchmarks.tasks.dialgrid.config import preset as make

        return make(preset, **overrides)

    def generate(
        self,
        preset: str,
        out: str | Path,
        jobs: int | None = None,
        progress: bool = True,
        overwrite: bool = False,
        verify: bool = False,
        **overrides: Any,
    ) -> dict:
        """Generate (or finish generating) the preset's dataset in `out`; returns the manifest.
        `verify` checks a finished one's files and regenerates the damaged ones."""
        from benchmarks.tasks.dialgrid.generate import generate

        cfg = self.config(preset, **overrides)
        return generate(cfg, out, jobs, progress, overwrite, verify)

    def load(self, root: str | Path, split: str) -> LoadResult:
        """The split as every task loads it, and each trajectory's scene checked as dialgrid
        replays it (`scene.check_scene`): one with a bad field is reported and skipped."""
        from benchmarks.tasks.dialgrid.scene import check_scene

        result = load_split(root, split)
        kept = []
        for traj in result.trajectories:
            try:
                check_scene(traj.scene, len(traj.subgoals), traj.path)
            except TrajFormatError as exc:
                result.errors.append(exc)
                continue
            kept.append(traj)
        result.trajectories = kept
        return result

    def make_env(self, max_steps: int | None = None, max_fails: int | None = None, **options: Any):
        from benchmarks.tasks.dialgrid.env import DialGridEnv

        if options:
            raise TypeError(
                f"dialgrid's environment takes max_steps and max_fails, not {', '.join(options)}"
            )
        return DialGridEnv(max_steps, max_fails)


@hookimpl
def register_tasks(register):
    register("dialgrid", DialGridTask, description=DialGridTask.description)
