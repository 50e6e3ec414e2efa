"""The encoder registry, filled by plugins through `register_encoders(register)`, and
`create_encoder`, which builds one by name.

>>> "tiny-resnet" in list_encoders("tiny-*")
True
"""

from __future__ import annotations

import inspect
from typing import Any

from encoders.base import MODALITIES, Encoder
from encoders.plugins import PluginSource
from mat.shared.registry import (
    Entry,
    RegistrationError,
    Registry,
    UnknownNameError,
    require_callable,
)

DEFAULT_PLUGINS = ("encoders.clip", "encoders.deberta", "encoders.minilm", "encoders.resnet")

EncoderInfo = Entry  # .value is the factory; .modality the one it was registered with


class EncoderRegistrationError(RegistrationError):
    """A plugin registered an encoder wrongly (a name taken, an unknown modality)."""


class UnknownEncoderError(UnknownNameError):
    pass


class EncoderOptionError(TypeError, ValueError):
    """An option the encoder's factory does not take (a TypeError, as an unexpected keyword
    is, and a ValueError: a wrong value of the user's config, reported in one line)."""


def _check(entry: Entry) -> None:
    modality = entry.info.get("modality")
    if modality not in MODALITIES:
        raise ValueError(f"modality {modality!r}; valid: {', '.join(MODALITIES)}")
    require_callable(entry)


ENCODERS = Registry(
    "encoder",
    sources=[PluginSource("encoders", "encoders.hookspecs", DEFAULT_PLUGINS)],
    check=_check,
    info={"modality": None},  # required: "text" or "image" (checked)
    errors=(EncoderRegistrationError, UnknownEncoderError),
)


def encoder_infos(pattern: str | None = None) -> list[Entry]:
    """The registrations whose names match the fnmatch `pattern`, sorted by name.

    Args:
        pattern: an fnmatch filter on the names; None matches every name.
    """
    return ENCODERS.by_name(pattern)


def list_encoders(pattern: str | None = None) -> list[str]:
    """Registered encoder names, sorted; `pattern` is an fnmatch filter. Builds nothing.

    Args:
        pattern: an fnmatch filter on the names; None matches every name.
    """
    return ENCODERS.names(pattern)


def encoder_info(name: str) -> Entry:
    """The registration of one encoder; an unknown name lists close matches and every name.

    Args:
        name: a registered encoder's name.
    """
    return ENCODERS.get(name)


def create_encoder(name: str, pretrained: bool | str = False, **overrides: Any) -> Encoder:
    """Build a registered encoder; the network is never touched.

    `pretrained=False` (the default) gives random weights; a path (or a tag of a local cache)
    loads real ones, or fails naming what it looked for. `overrides` change the architecture
    config (None values are dropped, so unset CLI options can be passed straight through).

    Args:
        name: a registered encoder's name.
        pretrained: False for random weights, or a path or local cache tag of real ones.
        **overrides: architecture options of the encoder's factory; None values are dropped.

    >>> enc = create_encoder("tiny-clip-text")
    >>> enc.encode(["go to the red ball"]).tokens.shape[-1] == enc.embed_dim
    True
    """
    factory = encoder_info(name).value
    overrides = {k: v for k, v in overrides.items() if v is not None}
    params = inspect.signature(factory).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return factory(pretrained=pretrained, **overrides)
    options = sorted(k for k in params if k != "pretrained")
    unknown = sorted(set(overrides) - set(options))
    if unknown:
        raise EncoderOptionError(
            f"encoder {name!r} has no option {', '.join(map(repr, unknown))}; "
            f"its options: {', '.join(options) or 'none'}"
        )
    if "pretrained" in params:
        return factory(pretrained=pretrained, **overrides)
    if pretrained:  # a factory without the parameter builds random (or built-in) weights only
        raise EncoderOptionError(
            f"encoder {name!r} loads no pretrained weights (its factory has no `pretrained` "
            f"parameter); got pretrained={pretrained!r}"
        )
    return factory(**overrides)
