"""Tasks: the built-in dialgrid, real DialFRED data, and any a plugin registers.

>>> from benchmarks.tasks import create_task
>>> create_task("dialgrid").presets
('quick', 'quick-template', 'quick-large-unseen', 'standard', 'tiny')
"""

from benchmarks.tasks.base import StepResult, SubgoalEnv, Task, TaskUnsupportedError, VectorEnv
from benchmarks.tasks.dataset import SPLITS, LoadResult, UnknownSplitError, load_split
from benchmarks.tasks.episodes import (
    QUESTION_TYPES,
    Answer,
    LowAction,
    Subgoal,
    SubgoalEpisode,
    Trajectory,
)
from benchmarks.tasks.hookspecs import hookimpl
from benchmarks.tasks.registry import (
    TaskInfo,
    TaskRegistrationError,
    UnknownTaskError,
    create_task,
    task_infos,
)
from benchmarks.tasks.traj import TrajFormatError, parse_trajectory, read_trajectory

__all__ = [
    "QUESTION_TYPES",
    "SPLITS",
    "Answer",
    "LoadResult",
    "LowAction",
    "StepResult",
    "Subgoal",
    "SubgoalEnv",
    "SubgoalEpisode",
    "Task",
    "TaskInfo",
    "TaskRegistrationError",
    "TaskUnsupportedError",
    "Trajectory",
    "TrajFormatError",
    "UnknownSplitError",
    "UnknownTaskError",
    "VectorEnv",
    "create_task",
    "hookimpl",
    "load_split",
    "parse_trajectory",
    "read_trajectory",
    "task_infos",
]
