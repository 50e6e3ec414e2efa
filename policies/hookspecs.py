"""The policy hook: plugins hand over variant names and their overrides; listing builds nothing."""

from encoders.hookspecs import hookspec


@hookspec
def register_policies(register):
    """Call register(name, overrides, description=...) for each variant; overrides is a dict of
    `PolicyConfig` fields (e.g. {"mat_sites": ("act",)})."""
