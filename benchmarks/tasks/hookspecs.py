"""The task hook: plugins hand over task names and factories; listing builds no task.

A plugin marks its implementation with this package's `hookimpl`.
"""

from pluggy import HookimplMarker, HookspecMarker

hookspec = HookspecMarker("dialmat")
hookimpl = HookimplMarker("dialmat")


@hookspec
def register_tasks(register):
    """Call register(name, factory, description=...) for each task; factory() -> Task (a Task
    class's `presets` attribute is what `dialmat tasks` lists)."""
