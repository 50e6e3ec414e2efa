"""The task hook: plugins hand over task names and factories; listing builds no task."""

from encoders.hookspecs import hookspec


@hookspec
def register_tasks(register):
    """Call register(name, factory, description=...) for each task; factory() -> Task."""
