"""The encoder hook: plugins hand over names and factories, so listing never builds a model."""

from encoders.plugins import hookimpl as hookimpl
from encoders.plugins import hookspec
from mat.shared.registry import Register


@hookspec
def register_encoders(register: Register) -> None:
    """Call register(name, factory, modality=..., description=...) for each encoder."""
