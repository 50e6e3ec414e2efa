"""The run-preset hook: plugins hand over named tables of run-config overrides.

A plugin marks its implementation with this package's `hookimpl`.
"""

# dialmat's one pair of markers (project "dialmat"), exported here for this package's plugins
from encoders.plugins import hookimpl as hookimpl
from encoders.plugins import hookspec


@hookspec
def register_presets(register):
    """Call register(name, overrides, description=..., seeds=N) for each run preset; overrides
    is a nested dict of `RunConfig` fields (e.g. {"train": {"epochs": 3}}), seeds the number of
    seeds an ablation runs by default. Optional: variants=(...), the variants an ablation runs
    by default; arms={variant: overrides}, a table over the preset's for one variant (applied
    after the variant's own, before --set); references=(...), the variants its ablation compares
    every other with by default."""
