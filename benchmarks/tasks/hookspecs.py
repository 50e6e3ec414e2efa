"""The task hook: plugins hand over task names and factories; listing builds no task.

A plugin marks its implementation with this package's `hookimpl`.
"""

# dialmat's one pair of markers (project "dialmat"), exported here for this package's plugins
from encoders.plugins import hookimpl as hookimpl
from encoders.plugins import hookspec


@hookspec
def register_tasks(register):
    """Call register(name, factory, description=...) for each task; factory() -> Task (a Task
    class's `presets` attribute is what `dialmat tasks` lists)."""
