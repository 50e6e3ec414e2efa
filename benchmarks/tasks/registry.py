"""Task names -> factories, filled by plugins through `register_tasks(register)`.

The built-ins (dialgrid, dialfred, wording) are plugins too; a third party adds a task from an
installed distribution's `dialmat.tasks` entry point, the same way.
"""

from __future__ import annotations

from benchmarks.tasks.base import Task
from encoders.plugins import PluginSource
from mat.shared.registry import (
    Entry,
    RegistrationError,
    Registry,
    UnknownNameError,
    require_callable,
)

DEFAULT_PLUGINS = (
    "benchmarks.tasks.dialgrid",
    "benchmarks.tasks.dialfred",
    "benchmarks.tasks.wording",
)

TaskInfo = Entry  # .value is the factory


class TaskRegistrationError(RegistrationError):
    """A plugin registered a task wrongly (a name taken twice)."""


class UnknownTaskError(UnknownNameError):
    pass


TASKS = Registry(
    "task",
    sources=[PluginSource("tasks", "benchmarks.tasks.hookspecs", DEFAULT_PLUGINS)],
    check=require_callable,
    errors=(TaskRegistrationError, UnknownTaskError),
)


def task_infos(pattern: str | None = None) -> list[Entry]:
    """Registrations whose names match the fnmatch `pattern`, sorted by name.

    Args:
        pattern: an fnmatch filter on the names; None matches every name.
    """
    return TASKS.by_name(pattern)


def task_presets(entry: Entry) -> tuple[str, ...]:
    """The data presets a task generates, read from its class: no task is built."""
    return tuple(getattr(entry.value, "presets", ()))


def create_task(name: str) -> Task:
    """Build a registered task.

    Args:
        name: a registered task's name.

    >>> create_task("dialgrid").name
    'dialgrid'
    >>> try:
    ...     create_task("dialgridd")
    ... except UnknownTaskError as exc:
    ...     print(*str(exc).split("? "), sep="?\\n")
    Unknown task 'dialgridd'. Did you mean: dialgrid, dialfred?
    Available: dialfred, dialgrid, wording
    """
    return TASKS.get(name).value()
