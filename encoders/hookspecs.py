"""The encoder hook: plugins hand over names and factories, so listing never builds a model."""

from pluggy import HookimplMarker, HookspecMarker

hookspec = HookspecMarker("dialmat")
hookimpl = HookimplMarker("dialmat")


@hookspec
def register_encoders(register):
    """Call register(name, factory, modality=..., description=...) for each encoder."""
