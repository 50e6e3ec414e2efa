"""The policy hook: plugins hand over variant names and their overrides; listing builds nothing.

A plugin marks its implementation with this package's `hookimpl`.
"""

# dialmat's one pair of markers (project "dialmat"), exported here for this package's plugins
from encoders.plugins import hookimpl as hookimpl
from encoders.plugins import hookspec


@hookspec
def register_policies(register):
    """Call register(name, overrides, description=..., label=..., paper=(SR, PWSR)) for each
    variant; overrides is a nested dict of `PolicyConfig` fields (e.g.
    {"mat": {"sites": ("act",)}}); label is its Table 1 row, paper the paper's numbers if any."""
