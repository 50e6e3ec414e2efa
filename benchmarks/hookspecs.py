"""The run-preset hook: plugins hand over named tables of run-config overrides.

A plugin marks its implementation with this package's `hookimpl`.
"""

from pluggy import HookimplMarker, HookspecMarker

hookspec = HookspecMarker("dialmat")
hookimpl = HookimplMarker("dialmat")


@hookspec
def register_presets(register):
    """Call register(name, overrides, description=..., seeds=N) for each run preset; overrides
    is a nested dict of `RunConfig` fields (e.g. {"train": {"epochs": 3}}), seeds the number of
    seeds an ablation runs by default."""
