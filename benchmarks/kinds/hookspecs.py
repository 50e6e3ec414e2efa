"""The run-kind hook: plugins hand over kinds of run that `dialmat ablate` can run.

A plugin marks its implementation with this package's `hookimpl`.
"""

# dialmat's one pair of markers (project "dialmat"), exported here for this package's plugins
from encoders.plugins import hookimpl as hookimpl
from encoders.plugins import hookspec


@hookspec
def register_kinds(register):
    """Call register(name, kind, description=...) for each kind of run; kind is a `RunKind`
    (an instance: building one must be cheap, its heavy imports inside its methods)."""
