"""The policy hook: plugins hand over variant names and their overrides; listing builds nothing.

A plugin marks its implementation with this package's `hookimpl`.
"""

from pluggy import HookimplMarker, HookspecMarker

hookspec = HookspecMarker("dialmat")
hookimpl = HookimplMarker("dialmat")


@hookspec
def register_policies(register):
    """Call register(name, overrides, description=..., label=..., paper=(SR, PWSR)) for each
    variant; overrides is a nested dict of `PolicyConfig` fields (e.g.
    {"mat": {"sites": ("act",)}}); label is its Table 1 row, paper the paper's numbers if any."""
