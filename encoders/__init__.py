"""Text and image encoders behind one interface, registered through pluggy, and the feature cache.

>>> import encoders
>>> enc = encoders.create_encoder("tiny-resnet")
>>> enc.modality, enc.embed_dim
('image', 64)
"""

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
from encoders.hookspecs import hookimpl, hookspec
from encoders.perturbations import PERTURBATIONS
from encoders.plugins import load_plugins, plugin_errors, plugin_manager
from encoders.registry import Entry, RegistrationError, Registry, UnknownNameError
from encoders.weights import WeightsNotFoundError

__all__ = [
    "DEFAULT_PLUGINS",
    "ENCODERS",
    "Entry",
    "MODALITIES",
    "PERTURBATIONS",
    "RegistrationError",
    "Registry",
    "UnknownNameError",
    "Encoder",
    "EncoderInfo",
    "EncoderOptionError",
    "EncoderRegistrationError",
    "Features",
    "UnknownEncoderError",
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
