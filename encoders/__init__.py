"""Text and image encoders behind one interface, registered through pluggy, and the feature cache.

The names below are imported on first use (PEP 562), so that `import encoders.progress` and the
other torch-free modules (the plugin manager) do not pull in torch and the encoder libraries.

>>> import encoders
>>> enc = encoders.create_encoder("tiny-resnet")
>>> enc.modality, enc.embed_dim
('image', 64)
>>> sorted(encoders.__all__) == sorted(encoders._EXPORTS)
True
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# public name -> the module that defines it
_EXPORTS = {
    "MODALITIES": "encoders.base",
    "Encoder": "encoders.base",
    "Features": "encoders.base",
    "DEFAULT_PLUGINS": "encoders.create",
    "ENCODERS": "encoders.create",
    "EncoderInfo": "encoders.create",
    "EncoderOptionError": "encoders.create",
    "EncoderRegistrationError": "encoders.create",
    "UnknownEncoderError": "encoders.create",
    "create_encoder": "encoders.create",
    "encoder_info": "encoders.create",
    "encoder_infos": "encoders.create",
    "list_encoders": "encoders.create",
    "hookimpl": "encoders.plugins",
    "hookspec": "encoders.plugins",
    "load_plugins": "encoders.plugins",
    "plugin_errors": "encoders.plugins",
    "plugin_manager": "encoders.plugins",
    "Entry": "mat.shared.registry",
    "RegistrationError": "mat.shared.registry",
    "Registry": "mat.shared.registry",
    "UnknownNameError": "mat.shared.registry",
    "WeightsNotFoundError": "encoders.weights",
}
__all__ = [  # the names of _EXPORTS, written out for tools that read them statically
    "DEFAULT_PLUGINS",
    "ENCODERS",
    "Encoder",
    "EncoderInfo",
    "EncoderOptionError",
    "EncoderRegistrationError",
    "Entry",
    "Features",
    "MODALITIES",
    "RegistrationError",
    "Registry",
    "UnknownEncoderError",
    "UnknownNameError",
    "WeightsNotFoundError",
    "create_encoder",
    "encoder_info",
    "encoder_infos",
    "hookimpl",
    "hookspec",
    "list_encoders",
    "load_plugins",
    "plugin_errors",
    "plugin_manager",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'encoders' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once: the next lookup is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


if TYPE_CHECKING:  # for type checkers and IDEs, which do not run __getattr__
    from encoders.base import MODALITIES, Encoder, Features
    from encoders.create import (
        DEFAULT_PLUGINS,
        ENCODERS,
        EncoderInfo,
        EncoderOptionError,
        EncoderRegistrationError,
        UnknownEncoderError,
        create_encoder,
        encoder_info,
        encoder_infos,
        list_encoders,
    )
    from encoders.plugins import (
        hookimpl,
        hookspec,
        load_plugins,
        plugin_errors,
        plugin_manager,
    )
    from encoders.weights import WeightsNotFoundError
    from mat.shared.registry import Entry, RegistrationError, Registry, UnknownNameError
