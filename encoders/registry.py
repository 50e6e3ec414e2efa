"""Encoder names -> factories, filled by plugins through `register_encoders(register)`."""

from __future__ import annotations

import fnmatch
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from encoders.base import MODALITIES, Encoder
from encoders.plugins import call_register_hook, check_unique, unknown_name


@dataclass(frozen=True)
class EncoderInfo:
    name: str
    factory: Callable[..., Encoder]
    modality: str
    description: str
    plugin: str  # the plugin module that registered it
    distribution: str | None  # the installed distribution it came from, if any


class EncoderRegistrationError(ValueError):
    """A plugin registered an encoder wrongly (a name taken, an unknown modality)."""


class UnknownEncoderError(KeyError):
    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


def _collect() -> dict[str, EncoderInfo]:
    found: dict[str, EncoderInfo] = {}

    def make_register(plugin: str, dist: str | None):
        def register(
            name: str, factory: Callable[..., Encoder], *, modality: str, description: str = ""
        ) -> None:
            if modality not in MODALITIES:
                raise EncoderRegistrationError(
                    f"plugin {plugin!r} registers encoder {name!r} with modality {modality!r}; "
                    f"valid: {', '.join(MODALITIES)}"
                )
            check_unique(found, "encoder", name, plugin, EncoderRegistrationError)
            found[name] = EncoderInfo(name, factory, modality, description, plugin, dist)

        return register

    call_register_hook("register_encoders", make_register, EncoderRegistrationError)
    return found


def encoder_infos(pattern: str | None = None) -> list[EncoderInfo]:
    """The registrations whose names match the fnmatch `pattern`, sorted by name."""
    infos = _collect()
    return [infos[n] for n in sorted(infos) if pattern is None or fnmatch.fnmatchcase(n, pattern)]


def list_encoders(pattern: str | None = None) -> list[str]:
    """Registered encoder names, sorted; `pattern` is an fnmatch filter. Builds nothing.

    >>> "tiny-resnet" in list_encoders("tiny-*")
    True
    """
    return [info.name for info in encoder_infos(pattern)]


def encoder_info(name: str) -> EncoderInfo:
    """The registration of one encoder; an unknown name lists close matches and every name."""
    infos = _collect()
    if name not in infos:
        raise UnknownEncoderError(unknown_name("encoder", name, infos))
    return infos[name]


def create_encoder(name: str, pretrained: bool | str = False, **overrides: Any) -> Encoder:
    """Build a registered encoder; the network is never touched.

    `pretrained=False` (the default) gives random weights; a path (or a tag of a local cache)
    loads real ones, or fails naming what it looked for. `overrides` change the architecture
    config (None values are dropped, so unset CLI options can be passed straight through).

    >>> enc = create_encoder("tiny-clip-text")
    >>> enc.encode(["go to the red ball"]).tokens.shape[-1] == enc.embed_dim
    True
    """
    info = encoder_info(name)
    overrides = {k: v for k, v in overrides.items() if v is not None}
    params = inspect.signature(info.factory).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        options = sorted(k for k in params if k != "pretrained")
        unknown = sorted(set(overrides) - set(options))
        if unknown:
            raise TypeError(
                f"encoder {name!r} has no option {', '.join(map(repr, unknown))}; "
                f"its options: {', '.join(options) or 'none'}"
            )
    return info.factory(pretrained=pretrained, **overrides)
