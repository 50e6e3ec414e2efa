"""Task names -> factories, filled by plugins through `register_tasks(register)`.

The built-ins (dialgrid, dialfred) are plugins too; a third party adds a task from an installed
distribution's `dialmat.tasks` entry point, the same way.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable
from dataclasses import dataclass

from benchmarks import hookspecs
from benchmarks.tasks.base import Task
from encoders.plugins import add_hookspecs, call_register_hook, check_unique, unknown_name

DEFAULT_PLUGINS = ("benchmarks.tasks.dialgrid", "benchmarks.tasks.dialfred")
add_hookspecs(hookspecs, "dialmat.tasks", DEFAULT_PLUGINS)


@dataclass(frozen=True)
class TaskInfo:
    name: str
    factory: Callable[[], Task]
    description: str
    plugin: str
    distribution: str | None


class TaskRegistrationError(ValueError):
    """A plugin registered a task wrongly (a name taken twice)."""


class UnknownTaskError(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


def _collect() -> dict[str, TaskInfo]:
    found: dict[str, TaskInfo] = {}

    def make_register(plugin: str, dist: str | None):
        def register(name: str, factory: Callable[[], Task], *, description: str = "") -> None:
            check_unique(found, "task", name, plugin, TaskRegistrationError)
            found[name] = TaskInfo(name, factory, description, plugin, dist)

        return register

    call_register_hook("register_tasks", make_register, TaskRegistrationError)
    return found


def task_infos(pattern: str | None = None) -> list[TaskInfo]:
    """Registrations whose names match the fnmatch `pattern`, sorted by name."""
    infos = _collect()
    return [infos[n] for n in sorted(infos) if pattern is None or fnmatch.fnmatchcase(n, pattern)]


def create_task(name: str) -> Task:
    """Build a registered task.

    >>> create_task("dialgrid").name
    'dialgrid'
    >>> try:
    ...     create_task("dialgridd")
    ... except UnknownTaskError as exc:
    ...     print(exc)
    Unknown task 'dialgridd'. Did you mean: dialgrid, dialfred? Available: dialfred, dialgrid
    """
    infos = _collect()
    if name not in infos:
        raise UnknownTaskError(unknown_name("task", name, infos))
    return infos[name].factory()
